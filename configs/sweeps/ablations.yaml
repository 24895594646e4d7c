# The paper's ablations on Stable Diffusion 1.5: the nine presets of configs/ablations/
# (full, then full with one change each), the shared data's photo sets onto Teddy and Spot,
# one seed. 5 sets x 2 meshes x 9 presets = 90 runs. Each is a GPU job, on the GPU through
# the set: keys below; drop them to run on the CPU, at minutes per step.
# The models: SD 1.5, the normal ControlNet and the depth ControlNet come from your Hugging
# Face cache (the presets' hub ids). Or add model.model=DIR to set: for a local SD folder.
# Do not override model.controlnet here: the depth row names its own. Without the weights,
# each run fails in one line naming --model. Read the table before it runs:
#   mitexture sweep configs/sweeps/ablations.yaml --dry-run
root: ../../../shared/data   # data paths start here; presets and out from this file
photos: [photos/backpack, photos/bear_plushie, photos/berry_bowl, photos/colorful_sneaker,
         photos/teapot]
meshes:
  teddy: meshes/teddy/teddy.obj
  spot: meshes/spot/spot.obj
envmaps: [studio]
presets:
  full: ../ablations/full.yaml
  no_controlnet: ../ablations/no_controlnet.yaml
  depth_controlnet: ../ablations/depth_controlnet.yaml
  sds_cfg1: ../ablations/sds_cfg1.yaml
  sds_cfg100: ../ablations/sds_cfg100.yaml
  keep_lora: ../ablations/keep_lora.yaml
  personalized_phi: ../ablations/personalized_phi.yaml
  cfg7_5: ../ablations/cfg7_5.yaml
  frozen_camera_encoder: ../ablations/frozen_camera_encoder.yaml
set: ["model.device=cuda", "render.variant=cuda_ad_rgb"]
seeds: [0]
evaluate:
  res: 256
  spp: 32
  clip: auto
  envmaps: [hdri/mud_road_puresky_1k.hdr, hdri/st_fagans_interior_1k.hdr]
resources: {cpus: 4, gpus: 1}
out: ../../sweep_ablations
