# One GPU (falls back to what is present with accelerator=auto).
defaults:
  - cpu
  - _self_
accelerator: auto
devices: 1
precision: 32-true            # bf16-mixed on Ampere or newer is safe for this model
