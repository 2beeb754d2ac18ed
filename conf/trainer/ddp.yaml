# Multi-GPU data parallel with Lightning's DDP. The batch size is per device.
defaults:
  - cpu
  - _self_
accelerator: gpu
devices: -1                   # all visible GPUs
strategy: ddp
sync_batchnorm: false
