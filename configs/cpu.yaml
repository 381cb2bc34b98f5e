# The embedded default: Meta-World MT10 on this 2-core CPU machine.
collect:
  tasks: [mt10]
  episodes_per_task: 50   # 45 demos per seen task (~38 after the hold-out), 50 videos per unseen task
  demo_fraction: 0.9
  camera: near            # the `workspace` view 0.2 m closer (docs/camera.md)
  resolution: 128
  workers: 2
  video_behaviour: play   # video episodes: the expert with play-like detours and noise (experiments/latent-motion)
data:
  resolution: 64          # the LAM and policy run at 64 px on this CPU (collected frames are 128 px)
  frame_offset_s: 0.167   # H = 13 steps at 80 Hz (the paper's H = 5 at 30 Hz); chosen by measurement, experiments/latent-horizon
  augment_shift: 3
lam:
  mode: unilarn
  image_size: 64
  quantiser: fsq          # 8 x 4 x 4 = 128 codes a token: the VQ codebooks' decoders ignored their codes
  changed_weight: 20.0    # the pixels that move weigh 21x in the decoders' MSE (experiments/latent-motion)
lam_train:
  steps: 1000             # sized so that `unilact pipeline` fits in an hour on 2 cores (docs/results/)
  batch_size: 32
  lr: 3.0e-4
  eval_every: 250
  ckpt_every: 250
policy:                   # docs/policy.md: each choice below and the experiment that decided it
  encoder: conv           # conv stem + spatial softmax: 16 keypoint tokens + 1 pooled token
  conv_channels: [16, 32, 32, 64]
  keypoints: 16
  conv_first_kernel: 3    # a plain BC's 3 x 3 first conv, and PyTorch's fan-in init for the front end:
  conv_init: fan_in       # under GPT-2's N(0, 0.02) its keypoint maps start flat (experiments/visual-front-end)
  visual_pool: 0
  text_pool: true         # the instruction as one mean-pooled MiniLM token
  action_skip: true       # the action MLP reads o_t's tokens and the text directly (a plain BC's route)
  action_context: latents # the action queries attend to the latent segment only
  width: 128
  depth: 4
  heads: 4
  mlp_hidden: 512         # at 128 the action MLP underfits (a plain BC at 128 fails push)
  image_size: 64
  patch: 8
pretrain:
  steps: 1000
  batch_size: 32
  lr: 5.0e-4
  eval_every: 500
  ckpt_every: 500
finetune:
  steps: 3000             # the `none` baseline trains pretrain + finetune = 4,000 steps
  batch_size: 32
  lr: 1.0e-3              # 5e-4 before: +2.6 / +5.1 points on seven tasks at 50 episodes (experiments/training-length)
  eval_every: 500
  ckpt_every: 500
eval:
  num_envs: 5             # 5 episodes of a task in lockstep, one batched policy call per re-plan
  pipeline_episodes: 10   # `unilact pipeline` evaluates 10 per task to fit its hour; `unilact eval` uses eval.episodes = 50
  baselines: [rgb, none]  # `none` trains pretrain + finetune steps, the pretrained variants' total; `none-ft`
                          # (finetune steps only) is left out to fit the hour (docs/results/README.md)
  pipeline_parallel: true # the baselines in a second 1-thread process beside UniLACT's stages
study:                    # `unilact study` (docs/study.md): its own dataset, 3 seeds x 2 budgets x 4 variants
  pool_episodes_per_task: 100   # video is cheap: 100 episodes of every MT10 task
  demo_fraction: 0.5            # 50 demos per seen task, 42 after the 15% hold-out; unseen tasks video only
  budgets: [10, all]            # demos per seen task in fine-tuning (finetune.demos_per_task)
  variants: [unilact, rgb, none, none-ft]
  seeds: 3
  episodes_per_task: 50
