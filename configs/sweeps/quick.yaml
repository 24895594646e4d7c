# A 2-preset smoke grid in about two minutes on a laptop CPU: the shared backpack photos onto
# Spot, VSD (the default) against SDS, at the quick preset's size. Paths are relative to
# this file. Run it with:  mitexture sweep configs/sweeps/quick.yaml --out sweep_quick
photos:
  backpack: ../../../shared/data/photos/backpack
meshes:
  spot: ../../../shared/data/meshes/spot/spot.obj
envmaps: [studio]
base: ../quick.yaml
presets:
  vsd: null
  sds: ../tiny_sds.yaml
seeds: [0]
evaluate: {res: 96, spp: 8, clip: none}
resources: {cpus: 1}
out: ../../sweep_quick
