# mitexture fit: the defaults, spelled out. Any key can be changed with --set key=value.
seed: 0
render:
  res: 256          # views are resampled to this size
  spp: 8            # the image compared with each photo
  spp_grad: 4       # the gradient (adjoint) pass
  spp_start: 0      # every step at spp / spp_grad (4: the first half at 4 / 2; worse under lamps)
  res_start: 1.0    # every step at render.res (0.5: the first half at half the width)
  max_depth: 3      # one bounce of interreflection (real objects interreflect)
  sampler: multijitter
  variant: llvm_ad_rgb
texture:
  res: 1024
  levels: 5         # multi-resolution bitmap pyramid
  detail_skip: auto # leave out the levels finer than a pixel of the views (see README)
optim:
  steps: 600
  batch: 1
  lr: 0.03
  lr_final: 0.003
  loss: srgb_mse
  clipped: lower_bound  # saturated (255) photo channels: "at least this bright"
  ema: 0.98
  moment_floor: 1.0   # Adam's denominator at least the level's mean second moment
  tv_roughness: 0.03
  tv_albedo: 0.03
  tv_metallic: 0.03
  metallic_prior: 0.005
