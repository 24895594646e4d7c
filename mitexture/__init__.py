"""mitexture: image-guided texture transfer (TextureDreamer) on Mitsuba 3.

Importing the package is cheap: mitsuba, drjit and torch are imported only by the
sub-packages that need them (``mitexture.render`` is the only one importing mitsuba).
"""

import os

from . import _llvm

_llvm.configure()
# torch's OpenMP threads spin for a while after each parallel region; with Dr.Jit's render
# threads in the same process, or other runs on the same cores (a sweep), that spinning
# takes the cores the others need: on 2 cores shared with two fits, 20 steps of the tiny
# prior took 103 s spinning and 5.3 s passive. Read when torch loads, so set before it is;
# a user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
