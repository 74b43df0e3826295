description: SET_POSITION_TARGET_GLOBAL_INT setpoints, landing where the policy stops
map: tinytown_block_1
start: [1120, 2120, 1.0]
instruction: "the Saint Aldate Church"
policy: scripted
speedup: max
on_arrival: land
setpoint_frame: global_int
timeout_s: 150
expect:
  reach_within_m: 10
  target_landmark: Saint Aldate Church
