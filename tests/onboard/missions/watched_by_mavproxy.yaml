description: a MAVProxy on the GCS port watches the flight and must see the agent's STATUSTEXT
map: tinytown_block_1
start: [1120, 2120, 0.0]
instruction: "Saint Aldates church"
policy: scripted
speedup: max
timeout_s: 150
expect:
  reach_within_m: 10
  target_landmark: Saint Aldate Church
  watched_by_mavproxy: true
