# @package model
# Non-auto-regression: training feeds the ground truth shifted right (teacher forcing, one causal pass); inference still rolls out.
decoding: nar  # ar | nar
