description: The README's demo episode (val_seen:2) flown by HETT with the shipped checkpoint; checks how the flight ends.
episode: val_seen:2
policy: hett
speedup: max
timeout_s: 300
expect:
  # the shipped checkpoint finds this target and stops there: its coarse goal and one fine step end 8.0 m
  # from the yellow car, where its progress passes its 0.78 stop threshold (arrived, exit 0, after 5 decisions;
  # measured on the built-in city with `fly --episode val_seen:2`; README "Quickstart")
  reach_within_m: 10
  outcome: arrived
