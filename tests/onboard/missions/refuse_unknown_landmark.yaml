description: no landmark of the map is named; the agent must refuse and never arm
map: tinytown_block_1
instruction: "go to the Eiffel Tower"
policy: scripted
speedup: max
timeout_s: 60
expect:
  refuse_to_start: true
