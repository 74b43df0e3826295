description: The README's demo episode (val_seen:2) flown by HETT with the shipped checkpoint, scored against its target (20 m).
episode: val_seen:2
policy: hett
speedup: max
timeout_s: 300
expect:
  reach_within_m: 20
  # the shipped checkpoint's progress head stays under its stop threshold here: the flight ends by the
  # 20-decision limit (step_limit, exit 3), within 20 m of the target (measured 17.2 m on the built-in
  # city, the same at every speedup under lockstep)
  outcome: step_limit
