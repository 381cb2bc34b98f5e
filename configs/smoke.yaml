# Every stage for real at tiny size (CI). Starts from the cpu preset.
extends: cpu
collect:
  tasks: [reach-v3, drawer-close-v3]
  episodes_per_task: 2
  resolution: 64
  max_steps: 150
  workers: 1
data:
  resolution: 32
lam:
  image_size: 32
  patch: 8
  fdm_patch: 8
  width: 64
  enc_width: 64
  fdm_width: 64
  codebook_size: 16
  unified_codebook_size: 16
  fsq_levels: [4, 4]      # 16 codes, the codebooks' size
  queries: 4
lam_train:
  steps: 20
  batch_size: 8
  eval_every: 10
  ckpt_every: 10
  log_every: 5
  warmup_steps: 5
policy:
  image_size: 32
  patch: 8
  visual_pool: 0
  enc_width: 32
  enc_depth: 1
  enc_heads: 2
  width: 64
  depth: 2
  heads: 2
  mlp_hidden: 64
pretrain:
  steps: 20
  batch_size: 8
  eval_every: 10
  ckpt_every: 10
  log_every: 5
  warmup_steps: 5
finetune:
  steps: 20
  batch_size: 8
  eval_every: 10
  ckpt_every: 10
  log_every: 5
  warmup_steps: 5
eval:
  tasks: [reach-v3, drawer-close-v3]
  episodes: 2
  pipeline_episodes: 2    # the cpu preset's 10 would make the smoke run slower
  max_steps: 100
  videos_per_task: 1
study:
  pool_episodes_per_task: 4
  demo_fraction: 0.75     # 3 demos of reach: 1 held out, 2 to fine-tune on, so the budgets 1 and all differ
  budgets: [1, all]
  seeds: 2
  episodes_per_task: 2
  n_boot: 1000
  lanes: 2                # two processes share the cells, one torch thread each
