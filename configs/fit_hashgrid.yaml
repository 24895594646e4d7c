# The neural BRDF field of TextureDreamer instead of bitmaps: a multi-resolution hash
# encoding + MLP queried at every texel's 3D point, baked into the same maps at the end.
# Smoother maps where views are few (see benchmarks/README.md); slower per step.
texture:
  kind: hashgrid
  res: 1024
hashgrid:
  levels: 16
  features: 2
  log2_table: 19
  base_res: 16
  per_level_scale: 1.447
  hidden: 64
  hidden_layers: 1
  lr_encoding: 0.01
  lr_mlp: 0.001
