description: The README's demo episode (val_seen:2) flown by HETT with the shipped checkpoint, scored against its target (20 m).
episode: val_seen:2
policy: hett
speedup: max
timeout_s: 300
expect:
  reach_within_m: 20
