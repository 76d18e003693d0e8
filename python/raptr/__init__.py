"""raptr: RAPTR radar pose estimation, on raptr's Rust engine, with NumPy arrays in and out.

The classes and functions come from the native module ``raptr._raptr``; each wires the Rust
library, so results equal ``raptr-infer``'s. Every call into the engine releases the GIL.

>>> import raptr
>>> est = raptr.Estimator()              # the bundled demo model (synthetic scenes only)
>>> hor, ver = raptr.read_heatmaps(path)  # [N, T, D, W], [N, T, D, H]
>>> results = est.infer(hor, ver)         # one SampleResult per sample
"""

from raptr._raptr import (
    BatchResult,
    Dataset,
    Estimator,
    EvalReport,
    HeatmapReader,
    Pose,
    PoseStream,
    Sample,
    SampleError,
    SampleResult,
    __version__,
    evaluate,
    open_dataset,
    read_heatmaps,
    synthesize,
)
from raptr import radar
from raptr.errors import (
    CalibrationError,
    CancelledError,
    ConfigError,
    EvaluationError,
    FileError,
    ForkError,
    InputError,
    OptionsError,
    RaptrError,
    RenderError,
    SampleFailedError,
    TensorError,
    WeightsError,
)

__all__ = [
    "BatchResult",
    "CalibrationError",
    "CancelledError",
    "ConfigError",
    "Dataset",
    "Estimator",
    "EvalReport",
    "EvaluationError",
    "FileError",
    "ForkError",
    "HeatmapReader",
    "InputError",
    "OptionsError",
    "Pose",
    "PoseStream",
    "RaptrError",
    "RenderError",
    "Sample",
    "SampleError",
    "SampleFailedError",
    "SampleResult",
    "TensorError",
    "WeightsError",
    "__version__",
    "evaluate",
    "open_dataset",
    "radar",
    "read_heatmaps",
    "synthesize",
]
