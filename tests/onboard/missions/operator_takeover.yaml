description: the operator switches to Hold at the second decision; the agent must stop commanding
map: tinytown_block_1
start: [1120, 2120, 0.0]
instruction: "the tavern called royal oak"
policy: scripted
speedup: max
timeout_s: 120
expect:
  operator_takeover_at_step: 1
