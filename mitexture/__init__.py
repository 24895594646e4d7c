"""mitexture: image-guided texture transfer (TextureDreamer) on Mitsuba 3.

Importing the package is cheap: mitsuba, drjit and torch are imported only by the
sub-packages that need them (``mitexture.render`` is the only one importing mitsuba).
"""

from . import _llvm

_llvm.configure()

__version__ = "0.1.0"
