description: The README's demo episode (val_seen:2) flown by HETT with the shipped checkpoint; checks how the flight ends.
episode: val_seen:2
policy: hett
speedup: max
timeout_s: 300
expect:
  # the shipped checkpoint finds this target and stops there: four coarse steps and four fine steps of 5 m
  # end 2.8 m from the yellow car, where its progress (0.884) passes its 0.88 stop threshold (arrived, exit 0,
  # after 9 decisions; measured on the built-in city with `fly --episode val_seen:2`; README "Quickstart")
  reach_within_m: 10
  outcome: arrived
