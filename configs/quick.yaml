# A transfer in well under a minute on a laptop CPU: for notebooks, sweep smoke tests and
# trying a grid before the real run. The look is rough (a small prior, few steps); the
# structure (prior on the photos, PGSD through the renderer, result folder) is the real one.
model:
  backend: tiny
tiny:
  size: 16
  channels: [8, 16]
  steps: 40
  batch: 8
  photo_res: 48
render:
  res: 48
  spp: 4
  views_res: 96
  views_spp: 8
texture:
  res: 64
optim:
  steps: 12
  checkpoint_every: 4
