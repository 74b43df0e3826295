description: A MAVProxy ground station on the GCS port watches the flight and sees the agent's STATUSTEXT.
instruction: "near {landmark:8}"
policy: scripted
speedup: max
timeout_s: 200
expect:
  reach_within_m: 10
  target_landmark: "{landmark:8}"
  watched_by_mavproxy: true
