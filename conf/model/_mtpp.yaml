# MTPP's knobs, shared by model=none|map|lane (each of those only chooses the map encoder).
# Mirrors mtpp.models.module.MTPPModule / mtpp.models.network.NetConfig; plain values, so load_from_checkpoint
# rebuilds it. Sizes shared with the data are interpolated from data.process (lane_points and history_features
# are checked against it before anything is built).
_target_: mtpp.models.module.MTPPModule
_recursive_: false
map_encoder: lane  # none | map | lane: which map input conditions the paths (set by model=none|map|lane)
decoding: ar  # ar | nar: training with own outputs fed back, or teacher forcing (set by the decoding group)
d_model: 128  # Transformer width (paper does not state it; FF is 4x)
encoder_layers: 6  # motion encoder layers (paper: 6)
decoder_layers: 6  # motion decoder layers (paper: 6)
heads: 8  # attention heads per layer (paper: 8)
ff_dim: 512  # feed-forward hidden size per layer (paper: 512)
dropout: 0.1  # dropout in the Transformer layers (probability)
fusion_dim: 512  # fusion linear layer output size (paper: 512)
map_dim: 32  # map/lane encoder FC output size (paper: 32), per lane in lane mode
history_features: 6  # per-step history features: rel x, y (m), vx, vy (m/s), ax, ay (m/s^2); checked
future_steps: ${data.process.future_steps}  # predicted steps: 6 s at 2 Hz, the data's
num_paths: 3  # predicted paths: one per candidate lane (left, middle, right) or learned mode
lane_points: 18  # centreline points per lane, 5 m apart: data.process.points_ahead + 1 (checked)
raster_size: ${data.process.raster_size}  # raster side in cells, the data's (used by map_encoder=map only)
classifier_dim: 256  # lane classifier hidden size (paper: MLP {256, 3})
generator_dim: 256  # trajectory generator hidden size (paper: MLP {256, 2})
position_scale: 10.0  # m; decoder positions are divided by it on input and its output multiplied (O(1) numbers)
alpha: 0.5  # loss weight: alpha * MSE (m^2) / mse_scale + (1 - alpha) * CE (nats)
mse_scale: 1.0  # m^2 the MSE is divided by in the loss (paper: 1; 100 = position_scale^2 puts MSE and CE on one scale)
label_smoothing: 0.0  # lane classifier label smoothing over the existing lanes (paper: 0)
prior: none  # none (paper: paths are decoded as positions) | cv: offsets from the constant-velocity path, x (t+1)/T
prior_gate: 0.0  # m per 0.5 s step; prior=cv: offsets x min(1, last input step / prior_gate): a standing car stands (0: off)
offset_scale: false  # prior=cv: a factor per future step on the offsets, 1 at start (0 = CV), fitted by a fine-tuning: by least squares on the training split before the first epoch, then fixed, where callbacks.offset_scale_fit is set (experiment=real), else by the optimiser; a pre-training has none
offset_scale_lr: 1.0e-2  # Adam rate of those factors when the optimiser fits them (no callbacks.offset_scale_fit)
offset_ridge: false  # prior=cv: instead of offset_scale, a linear correction of the offsets per step and speed band in the agent's heading frame, W [along, across, 1]; starts as the network's own offsets; fitted in closed form by ridge regression on the training split before the first epoch (callbacks.offset_scale_fit.lambdas), then fixed; a pre-training has none
lane_prior: false  # offset_scale: per speed band, the fit (callbacks.offset_scale_fit) may shrink the factors toward LANE_CV (constant velocity along the car's own lane) instead of CV, where the nested leave-one-training-scene-out says so; a pre-training has none
offset_bands: []  # m/s, increasing; offset_scale: speed edges of bands with factors of their own (the speed of the last input step; [8]: below and from 8 m/s)
prior_power: 1.0  # prior=cv: the offsets grow as ((t+1)/T)^prior_power (1: linear; 2: as a constant acceleration departs from CV)
lr: 5.0e-4  # Adam initial learning rate (paper: 0.0005)
lr_decay: 0.9999  # ExponentialLR gamma, applied every optimizer step (paper: 0.9999)
freeze: []  # network parts not trained (fine-tuning): motion_encoder, map_encoder, fusion, classifier, memory_proj, cond_proj, decoder, offset_scale
incremental: true  # key/value-cached decoding for rollouts (false: naive re-run, reference)
plot_every_n_epochs: 1  # TensorBoard prediction figures every n validation epochs (0: never)
process: ${data.process}  # the processing the model is trained on: saved in the checkpoint for eval and Predictor
