"""The radar front end: raw TI radar captures (DCA1000 ``.bin`` files or UDP packet dumps) to
the heatmaps the model reads, on raptr's chain (range FFT, Doppler, angle, resampling onto a
grid). Present when the package was built with its ``radar`` feature (the default).

>>> desc = raptr.radar.Description("weights/radar/iwr1843.json")
>>> hor = raptr.radar.heatmaps("h.bin", desc, grid="mmvr", view="horizontal")  # [N, D, L]
>>> for frame in raptr.radar.CaptureReader("h.bin", desc):  # complex64 [chirps, rx, samples]
...     pass
"""

from raptr._raptr import CaptureReader
from raptr._raptr import RadarDescription as Description
from raptr._raptr import radar_heatmaps as heatmaps

__all__ = ["CaptureReader", "Description", "heatmaps"]
