"""DBStereo: real-time stereo matching with a 4D cost volume aggregated by 2D convolutions.

This package's top level imports no torch: the service uses ``dbstereo.manifest`` and
``dbstereo.formats`` without it.
"""

__version__ = "0.1.0"
