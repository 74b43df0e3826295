description: The demo episode flown by HETT with the shipped checkpoint, scored against its target (20 m).
episode: demo
policy: hett
speedup: 10
timeout_s: 300
expect:
  reach_within_m: 20
