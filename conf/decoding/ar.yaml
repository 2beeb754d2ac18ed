# @package model
# Auto-regression: training and inference feed the model's own previous outputs back (the paper's choice).
decoding: ar  # ar | nar
