# The shared data's full grid with the tiny backend: every photo set onto every mesh, VSD
# against SDS, two seeds, evaluated under the studio light and relit under two HDRIs.
# 5 sets x 5 meshes x 2 presets x 2 seeds = 100 runs (~5 min each on 2 CPU cores).
#   mitexture sweep configs/sweeps/paper.yaml --executor ray [--address ray://HEAD:10001]
# Read what each run computes first (backend, eps_phi, rho, CFG of psi and phi, condition,
# texture): mitexture sweep configs/sweeps/paper.yaml --dry-run. The paper's Table 3 rows
# on Stable Diffusion are configs/sweeps/ablations.yaml.
root: ../../../shared/data   # data paths start here; presets and out from this file
photos: [photos/backpack, photos/bear_plushie, photos/berry_bowl, photos/colorful_sneaker,
         photos/teapot]
meshes:
  teddy: meshes/teddy/teddy.obj
  spot: meshes/spot/spot.obj
  animal: meshes/animal/animal.obj
  teapot: meshes/teapot_newell/teapot.obj
  bowl: meshes/evo_bowl/evo_bowl.gltf
envmaps: [studio]
presets:
  vsd: null
  sds: ../tiny_sds.yaml
seeds: [0, 1]
evaluate:
  res: 256
  spp: 32
  clip: auto
  envmaps: [hdri/mud_road_puresky_1k.hdr, hdri/st_fagans_interior_1k.hdr]
resources: {cpus: 2}
out: ../../sweep_paper
