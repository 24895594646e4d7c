# mitexture transfer: the Stable Diffusion defaults, spelled out. The method is the paper's:
# PGSD (VSD without LoRA), eps_phi the original SD 1.5 plus a trained camera encoder, the
# normal ControlNet, CFG 1. Two choices are this project's, both measured in
# benchmarks/README.md. The texture is a bitmap pyramid; the paper's hash-grid field is
# configs/ablations/full.yaml. And the denoisers see a render with more samples per pixel
# than the render the gradient flows through.
seed: 0
render:
  res: 512          # the render is resized to the model's resolution before the VAE
  spp: 2            # the differentiable render (the gradient)
  forward_spp: 32   # the image the denoisers see: noise 0.13 of the texture contrast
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
  cfg_phi: 1.0
  t_min: 0.02
  t_max: 0.98
optim:
  steps: 2000
  lr: 0.01
  lr_final: 0.003
