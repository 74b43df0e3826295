description: The operator switches the vehicle to Hold right after the first decision; the agent stops commanding.
instruction: "Fly to {landmark:5}"
policy: scripted
speedup: max
timeout_s: 180
expect:
  operator_takeover_at_step: 0
