# The cpu preset at the budget where its no-latent policy clears 70% seen (73.4 / 85.4% at two seeds
# with 38 demos per task, 88-90% with 76; experiments/demos-and-budget): the plain BC's front-end
# sizes, batch 64, a ±4 px shift, and 7x the cpu preset's fine-tuning samples — pretrain 3,500 +
# finetune 10,500 = 14,000 steps of 64 (896 k samples; `none` trains all 14,000). On one CPU thread:
# about 1.5-2 h for the no-latent policy and 2.5 h or more for a latent variant; minutes of training
# on a GPU. It does not fit the cpu preset's hour. Stage 3's latent loss at weight 0.1, not the
# paper's 1.0 (paper_calvin keeps 1.0): at this budget 1.0 costs UniLACT 16 points against no
# latents, 0.1 none resolvable, on two whole latent chains (experiments/latent-weight,
# experiments/second-latent-chain). The cpu preset keeps 1.0: at its budget the weight changes
# nothing (60.3% at 0.1 and at 1.0, experiments/cross-cpu-reproduction).
extends: cpu
data:
  augment_shift: 4
policy:
  conv_channels: [32, 64, 64, 128]
  keypoints: 32
  latent_weight: 0.1   # stage 3's L_latent weight; the paper's 1.0 costs 16 points here
pretrain:
  steps: 3500
  batch_size: 64
finetune:
  steps: 10500
  batch_size: 64
eval:
  pipeline_episodes: 50   # the bar's measure; ~5 min a policy here
study:                    # `unilact study --preset cpu_long` (docs/study.md): the question at this budget
  pool_episodes_per_task: 100   # 100 episodes of every MT10 task
  demo_fraction: 0.9            # 90 demos per seen task, ~76 after the hold-out; unseen tasks video only
  budgets: [all, 10]            # the all-demo budget runs first
  variants: [unilact, rgb, none]
  seeds: 2
  episodes_per_task: 50
  lanes: 2                      # two processes share the cells, one torch thread each (~2x on 2 cores)
