"""Test fixtures: tiny, randomly initialised models in the layouts real weights come in, and
known-answer data made by code.

No weights can be downloaded on the development machines, so the tests, benchmarks and GPU
checks build Stable Diffusion components, a ControlNet, a TAESD and a CLIP from small configs
(the real diffusers / transformers classes) and save them as the hub stores them; the product
code then reads them back through exactly the path real weights take.

* :mod:`mitexture.testing.random_sd`: SD 1.5-style pipeline folders, ControlNet, TAESD, a
  CLIP-style tokenizer built offline.
* :mod:`mitexture.testing.random_clip`: a tiny CLIP in a CLIP hub repo's layout.
* :mod:`mitexture.testing.procedural`: the procedural sample, known-answer data made by
  code (a vase with analytic uvs, its ground-truth maps, the sky, views rendered by the
  project's renderer; a transfer case onto a second shape).

Product code never imports this package (a test walks the package to check it); it ships with
mitexture only so that scripts outside ``tests/`` can build the same models.
"""
