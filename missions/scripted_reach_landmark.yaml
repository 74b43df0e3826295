description: >
  The flight loop end to end on the built-in city: a landmark name (the map's second), grounded and flown to by the
  scripted stand-in policy (NOT HETT: it flies to the landmark's centroid).
instruction: "Fly to {landmark:1} and hold above it"
policy: scripted
speedup: max
timeout_s: 180
expect:
  reach_within_m: 10
  target_landmark: "{landmark:1}"
