# Slower and better: two views per step, more samples, a 2048 texture.
render:
  spp: 16
  spp_grad: 8
texture:
  res: 2048
  levels: 6
optim:
  steps: 2000
  batch: 2
