# mitexture transfer: the defaults, spelled out (the paper's setting on Stable Diffusion 1.5).
seed: 0
render:
  res: 512          # the render is resized to the model's resolution before the VAE
  spp: 2
  max_depth: 2
texture:
  kind: bitmap
  res: 1024
model:
  backend: diffusers
  model: stable-diffusion-v1-5/stable-diffusion-v1-5
  controlnet: lllyasviel/control_v11p_sd15_normalbae
  condition: normal
personalize:
  steps: 400
  lr: 5.0e-6
  token: sks
  class_word: object
guidance:
  mode: vsd
  phi: base
  camera_encoder: train
  camera_lr: 1.0e-4
  cfg: 1.0
  t_min: 0.02
  t_max: 0.98
optim:
  steps: 2000
  lr: 0.01
  lr_final: 0.003
