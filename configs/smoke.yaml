# Every stage for real at tiny size (CI). Starts from the cpu preset.
extends: cpu
collect:
  tasks: [reach-v3, drawer-close-v3]
  episodes_per_task: 2
  resolution: 64
  max_steps: 150
  workers: 1
