# Multi-GPU data parallel with Lightning's DDP (bf16-mixed, as trainer=gpu). The batch size is per device; each
# process trains on its share of every epoch and scores its share of val/test (mtpp.data.sampler).
# On CPUs: trainer=ddp trainer.accelerator=cpu trainer.devices=2 trainer.precision=32-true (gloo).
defaults:
  - gpu
  - _self_
accelerator: gpu
devices: -1                   # all visible GPUs
strategy: ddp
sync_batchnorm: false
