# One GPU (falls back to what is present with accelerator=auto).
defaults:
  - cpu
  - _self_
accelerator: auto
devices: 1
precision: bf16-mixed         # bfloat16 autocast (Ampere or newer; older GPUs: 16-mixed or 32-true, see
                              # mtpp.config_checks.precision_problem); the weights stay float32
