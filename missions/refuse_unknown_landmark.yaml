description: An instruction that names no landmark of the map is refused before anything arms.
instruction: "Go to the Eiffel Tower and land"
policy: scripted
timeout_s: 90
expect:
  refuse_to_start: true
