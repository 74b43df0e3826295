description: a typo'd instruction on the tiny test city, flown by the scripted stand-in policy (not HETT)
map: tinytown_block_1
start: [1120, 2120, 0.0]
instruction: "Fly over to the merton hal and wait above it"
policy: scripted
speedup: max
timeout_s: 120
expect:
  reach_within_m: 10
  target_landmark: Merton Hall
