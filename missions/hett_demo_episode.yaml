description: The README's demo episode (val_seen:2) flown by HETT with the shipped checkpoint; checks how the flight ends.
episode: val_seen:2
policy: hett
speedup: max
timeout_s: 300
expect:
  # the shipped checkpoint finds this target: its coarse goal lands 4-5 m from the yellow car and the fine
  # stage ends 2.6 m from it, but its progress (at most 0.878) stays under its 0.88 stop threshold, so the flight
  # ends by the 20-decision limit (step_limit, exit 3), a success by distance, not by its stop (measured on
  # the built-in city, the same at every speedup under lockstep; README "Quickstart")
  reach_within_m: 10
  outcome: step_limit
