description: The README's demo episode (val_seen:2) flown by HETT with the shipped checkpoint; checks how the flight ends.
episode: val_seen:2
policy: hett
speedup: max
timeout_s: 300
expect:
  # the shipped checkpoint does not find this target: its coarse goal lands about 33 m from the yellow car and
  # the fine stage then turns back and forth (5 m there and back) with its progress at 0.62-0.64, under its
  # 0.68 stop threshold, until the 20-decision limit (step_limit, exit 3), 33.1 m from the target (measured on
  # the built-in city, the same at every speedup under lockstep; README "Quickstart")
  outcome: step_limit
