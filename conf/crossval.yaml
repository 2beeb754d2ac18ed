# The methods of `python -m mtpp.crossval --methods ...` (leave-one-scene-out on real scenes), not a train.py
# config: each method is the row label of its tables and the train.py overrides of its folds (the fold's data,
# split and run folder follow them, see mtpp.crossval.fold_command). A method's key names its output folder.
# Recurring parts: "experiment=real" is the recipe (pre-training on the synthetic world, then fine-tuning);
# an ablation is the recipe with one or two things changed; "trainer.max_epochs=0" (last) keeps the pre-trained
# weights as they are (what the fine-tuning adds); "model.offset_scale=false model.offset_bands=[]
# model.lane_prior=false": no offsets' factors, so no speed bands and no LANE_CV target of them;
# "callbacks.offset_scale_fit.shrink=null": the least-squares factors as they are (and so CV as their target);
# "data.process.frame=heading data.rotation=false": motion along +x, so no rotation augmentation.
methods:
  recipe:
    label: MTPP (experiment=real)
    overrides:
      - experiment=real
  paper:  # the paper's model and loss (no prior, MSE in m^2, no smoothing, lr 5e-4), real scenes only, same budget
    label: MTPP (paper defaults, real only)
    overrides:
      - experiment=real
      - pretrain=null
      - model.prior=none
      - model.offset_scale=false
      - model.lane_prior=false
      - model.offset_bands=[]
      - model.mse_scale=1.0
      - model.label_smoothing=0.0
      - model.lr=5.0e-4
      - model.freeze=[]
      - data.scale=null
  ridge:  # the offsets corrected by ridge regression (heading frame, per step and band), not only shrunk
    label: recipe with a ridge-regression correction of the offsets
    overrides:
      - experiment=real
      - model.offset_scale=false
      - model.lane_prior=false
      - model.offset_ridge=true
  cv-target:  # the recipe before LANE_CV: every speed band's factors shrink toward CV
    label: recipe shrinking toward CV only (no LANE_CV target)
    overrides:
      - experiment=real
      - model.lane_prior=false
  # ablations: the recipe with one or two things changed
  world-round2:  # pre-trained on the round-2 world (its fast traffic calibrated on the real scenes' speed bands)
    label: recipe pre-trained on the round-2 world (fast traffic calibrated)
    overrides:
      - experiment=real_world_round2
  pretrained-only:  # the pre-trained weights as they are (0 fine-tuning epochs)
    label: recipe without fine-tuning (synthetic only)
    overrides:
      - experiment=real
      - trainer.max_epochs=0
  classifier-only:  # no offsets' factors: the fine-tuning adapts the lane classifier alone
    label: recipe fine-tuning the lane classifier only (no offsets' factors)
    overrides:
      - experiment=real
      - model.offset_scale=false
      - model.lane_prior=false
      - model.offset_bands=[]
  ls-factors:  # one band of factors (no speed bands), the least-squares ones as they are (no nested choice)
    label: recipe with one band of least-squares factors, not shrunk
    overrides:
      - experiment=real
      - model.offset_bands=[]
      - callbacks.offset_scale_fit.shrink=null
  no-bands:  # one band of factors, shrunk by the nested choice
    label: recipe with one band of factors (no speed bands)
    overrides:
      - experiment=real
      - model.offset_bands=[]
  no-shrink:  # two speed bands, the least-squares factors as they are
    label: recipe with the least-squares factors not shrunk (no nested choice)
    overrides:
      - experiment=real
      - callbacks.offset_scale_fit.shrink=null
  bands-6:  # the bands' edge at 6 m/s instead of 8
    label: recipe with the speed bands split at 6 m/s
    overrides:
      - experiment=real
      - model.offset_bands=[6.0]
  bands-10:  # ... at 10 m/s
    label: recipe with the speed bands split at 10 m/s
    overrides:
      - experiment=real
      - model.offset_bands=[10.0]
  bands-4-8-12:  # four bands
    label: recipe with four speed bands (4, 8, 12 m/s)
    overrides:
      - experiment=real
      - model.offset_bands=[4.0,8.0,12.0]
  gradient-factors:  # the factors fitted by Adam instead
    label: recipe with the offsets' factors fitted by Adam (lr 1e-2), not least squares
    overrides:
      - experiment=real
      - callbacks.offset_scale_fit=null
  full-finetune:  # fine-tune the whole network
    label: recipe fine-tuning the whole network
    overrides:
      - experiment=real
      - model.freeze=[]
  gentle-finetune:  # the whole network, fewer epochs at a tenth of the rate
    label: recipe fine-tuning the whole network, 5 epochs at lr 5e-5
    overrides:
      - experiment=real
      - model.freeze=[]
      - model.lr=5.0e-5
      - trainer.max_epochs=5
  quadratic:  # offsets grow as t^2
    label: recipe with offsets as t^2
    overrides:
      - experiment=real
      - model.prior_power=2.0
  quadratic-pretrained-only:
    label: recipe with offsets as t^2, without fine-tuning
    overrides:
      - experiment=real
      - model.prior_power=2.0
      - trainer.max_epochs=0
  no-scale:  # without scale augmentation in the pre-training
    label: recipe without scale augmentation
    overrides:
      - experiment=real
      - data.scale=null
  no-scale-pretrained-only:
    label: recipe without scale augmentation, without fine-tuning
    overrides:
      - experiment=real
      - data.scale=null
      - trainer.max_epochs=0
  heading:  # the heading frame: motion along +x, so no rotation augmentation
    label: recipe in the heading frame
    overrides:
      - experiment=real
      - data.process.frame=heading
      - data.rotation=false
  heading-pretrained-only:
    label: recipe in the heading frame, without fine-tuning
    overrides:
      - experiment=real
      - data.process.frame=heading
      - data.rotation=false
      - trainer.max_epochs=0
  no-gate:  # standing cars get the decoded offsets too
    label: recipe without the speed gate
    overrides:
      - experiment=real
      - model.prior_gate=0.0
  mirror:  # half the training samples mirrored: left-hand traffic too
    label: recipe with mirror augmentation (p 0.5)
    overrides:
      - experiment=real
      - data.mirror=0.5
  mirror-pretrained-only:
    label: recipe with mirror augmentation (p 0.5), without fine-tuning
    overrides:
      - experiment=real
      - data.mirror=0.5
      - trainer.max_epochs=0
  no-pretrain:  # trained on the real scenes only, the whole network at the paper's rate
    label: recipe without pre-training
    overrides:
      - experiment=real
      - pretrain=null
      - model.freeze=[]
      - model.lr=5.0e-4
  no-prior:  # no CV prior, so no offsets' factors
    label: recipe without the CV prior
    overrides:
      - experiment=real
      - model.prior=none
      - model.offset_scale=false
      - model.lane_prior=false
      - model.offset_bands=[]
  paper-loss:  # the paper's loss: MSE in m^2, no label smoothing
    label: recipe with the paper's loss (MSE in m², no smoothing)
    overrides:
      - experiment=real
      - model.mse_scale=1.0
      - model.label_smoothing=0.0

# Named lists of methods, in their tables' order
groups:
  default: [recipe, paper]  # `--methods` when none are named
  # the README's main cross-validation table (make results, seed 0): the recipe, its variants, the paper's defaults
  crossval: [recipe, cv-target, ls-factors, classifier-only, pretrained-only, paper]
  # the same folds with training seeds 1-4 (pre-training and fine-tuning): how much of the difference between the
  # recipe, its CV-only target, its one band of least-squares factors, the lane classifier alone and their pre-trained weights is luck
  seeds: [recipe, cv-target, ls-factors, classifier-only, pretrained-only]
  # the recipe's ablations (seed 0), a step and a block of their own: 5 more pre-trainings, ~1.5 h on 2 cores
  ablations:
    - ridge
    - world-round2
    - no-bands
    - no-shrink
    - bands-6
    - bands-10
    - bands-4-8-12
    - gradient-factors
    - full-finetune
    - gentle-finetune
    - no-gate
    - quadratic
    - quadratic-pretrained-only
    - no-scale
    - no-scale-pretrained-only
    - heading
    - heading-pretrained-only
    - mirror
    - mirror-pretrained-only
