# A 2-preset smoke grid in about two minutes on a laptop CPU: the bundled bear_plushie photos
# onto the bundled Spot, VSD (the default) against SDS, at the quick preset's size. Paths are
# relative to this file (the data ships in scenes/). Run it with:
#   mitexture sweep configs/sweeps/quick.yaml --out sweep_quick
photos:
  bear_plushie: ../../scenes/photos/bear_plushie
meshes:
  spot: ../../scenes/meshes/spot/spot.obj
envmaps: [studio]
base: ../quick.yaml
presets:
  vsd: null
  sds: ../tiny_sds.yaml
seeds: [0]
evaluate: {res: 96, spp: 8, clip: none}
resources: {cpus: 1}
out: ../../sweep_quick
