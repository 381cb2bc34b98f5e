# The embedded default: Meta-World MT10 on this 2-core CPU machine.
collect:
  tasks: [mt10]
  episodes_per_task: 20
  camera: workspace
  resolution: 128
  workers: 2
