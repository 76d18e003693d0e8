"""Type stubs of the native module (checked against it by mypy's stubtest in CI)."""

from collections.abc import Callable, Sequence
from os import PathLike
from typing import Any, final

import numpy as np
import numpy.typing as npt

_Path = str | PathLike[str]
_F32 = npt.NDArray[np.float32]

__version__: str
__all__ = [
    "__version__",
    "Estimator",
    "Pose",
    "SampleError",
    "SampleResult",
    "BatchResult",
    "PoseStream",
    "HeatmapReader",
    "Dataset",
    "Sample",
    "EvalReport",
    "read_heatmaps",
    "open_dataset",
    "evaluate",
    "synthesize",
    "_input_address",
    "RadarDescription",
    "CaptureReader",
    "radar_heatmaps",
]

@final
class Estimator:
    def __new__(
        cls,
        weights: _Path | None = None,
        calib: _Path | None = None,
        *,
        kernels: str | None = None,
        threads: int | None = None,
        onnx_config: _Path | None = None,
    ) -> Estimator: ...
    @staticmethod
    def random(
        config: _Path,
        *,
        seed: int = 0,
        calib: _Path | None = None,
        kernels: str | None = None,
        threads: int | None = None,
    ) -> Estimator: ...
    def infer(
        self,
        hor: npt.NDArray[Any],
        ver: npt.NDArray[Any],
        *,
        threshold: float = 0.5,
        max_people: int | None = None,
        max_non_finite: float = 0.5,
        initial_poses: bool = False,
    ) -> list[SampleResult]: ...
    def infer_arrays(
        self,
        hor: npt.NDArray[Any],
        ver: npt.NDArray[Any],
        *,
        threshold: float = 0.5,
        max_people: int | None = None,
        max_non_finite: float = 0.5,
    ) -> BatchResult: ...
    def _timed_infer(
        self, hor: npt.NDArray[Any], ver: npt.NDArray[Any], *, threshold: float = 0.5
    ) -> tuple[list[SampleResult], float]: ...
    @property
    def config(self) -> dict[str, Any]: ...
    @property
    def calibration(self) -> dict[str, Any]: ...
    @property
    def weights(self) -> dict[str, Any]: ...
    @property
    def kernels(self) -> str: ...
    @property
    def threads(self) -> int: ...
    @property
    def joint_names(self) -> list[str]: ...

@final
class SampleError:
    @property
    def kind(self) -> str: ...
    @property
    def message(self) -> str: ...

@final
class Pose:
    @property
    def score(self) -> float: ...
    @property
    def query(self) -> int: ...
    @property
    def track(self) -> int | None: ...
    @property
    def joints(self) -> _F32: ...
    @property
    def radar(self) -> _F32: ...
    @property
    def normalized(self) -> _F32: ...
    @property
    def pixel(self) -> _F32 | None: ...
    @property
    def initial_joints(self) -> _F32 | None: ...

@final
class SampleResult:
    @property
    def poses(self) -> list[Pose]: ...
    @property
    def error(self) -> SampleError | None: ...
    @property
    def frame_id(self) -> int | None: ...
    @property
    def ok(self) -> bool: ...

@final
class BatchResult:
    @property
    def scores(self) -> _F32: ...
    @property
    def joints(self) -> _F32: ...
    @property
    def valid(self) -> npt.NDArray[np.bool_]: ...
    @property
    def errors(self) -> list[SampleError | None]: ...

@final
class PoseStream:
    def __new__(
        cls,
        estimator: Estimator,
        *,
        threshold: float = 0.5,
        max_people: int | None = None,
        max_non_finite: float = 0.5,
    ) -> PoseStream: ...
    def push(self, frame_id: int, hor: _F32, ver: _F32) -> SampleResult: ...
    def reset(self) -> None: ...

@final
class HeatmapReader:
    def __new__(
        cls, path: _Path, estimator: Estimator | None = None, *, batch_size: int = 8
    ) -> HeatmapReader: ...
    def __len__(self) -> int: ...
    def __iter__(self) -> HeatmapReader: ...
    def __next__(self) -> tuple[_F32, _F32]: ...
    @property
    def keys(self) -> tuple[str, str]: ...

@final
class Sample:
    @property
    def name(self) -> str: ...
    @property
    def day(self) -> int | None: ...
    @property
    def hor(self) -> _F32: ...
    @property
    def ver(self) -> _F32: ...
    @property
    def joints(self) -> npt.NDArray[np.float64]: ...
    @property
    def boxes(self) -> npt.NDArray[np.float64]: ...

@final
class Dataset:
    def __len__(self) -> int: ...
    def __getitem__(self, index: int, /) -> Sample: ...
    def shard_names(self, shard: str | tuple[int, int]) -> list[str]: ...
    @property
    def names(self) -> list[str]: ...
    @property
    def layout(self) -> str: ...
    @property
    def path(self) -> str: ...
    @property
    def identity(self) -> dict[str, Any]: ...

@final
class EvalReport:
    def table(self) -> str: ...
    def to_json(self) -> str: ...
    @staticmethod
    def from_json(text: str) -> EvalReport: ...
    @staticmethod
    def merge(reports: Sequence[EvalReport], partial: bool = False) -> EvalReport: ...
    @property
    def metrics(self) -> dict[str, Any]: ...
    @property
    def shards(self) -> list[str]: ...
    @property
    def failed(self) -> list[tuple[str, str, str]]: ...
    @property
    def identity(self) -> dict[str, Any]: ...

def read_heatmaps(path: _Path, estimator: Estimator | None = None) -> tuple[_F32, _F32]: ...
def open_dataset(
    path: _Path, split: _Path | None = None, *, estimator: Estimator | None = None
) -> Dataset: ...
def synthesize(
    path: _Path,
    count: int = 64,
    *,
    seed: int = 0,
    max_people: int = 3,
    estimator: Estimator | None = None,
    calib: _Path | None = None,
) -> None: ...
def evaluate(
    dataset: Dataset,
    predictor: Estimator | _Path,
    *,
    shard: str | tuple[int, int] | None = None,
    batch_size: int = 8,
    skip_bad: bool = False,
    save_predictions: _Path | None = None,
    threshold: float = 0.5,
    max_people: int | None = None,
    max_non_finite: float = 0.5,
    calib: _Path | None = None,
    progress: Callable[[int, int], object] | None = None,
) -> EvalReport: ...
def _input_address(maps: npt.NDArray[Any]) -> int: ...

@final
class RadarDescription:
    def __new__(cls, path: _Path) -> RadarDescription: ...
    @staticmethod
    def from_json(text: str) -> RadarDescription: ...
    @property
    def frame_bytes(self) -> int: ...
    @property
    def range_resolution_m(self) -> float: ...
    def to_dict(self) -> dict[str, Any]: ...

def radar_heatmaps(
    path: _Path,
    description: RadarDescription,
    *,
    grid: str = "mmvr",
    view: str = "horizontal",
    format: str = "bin",
    packet_bytes: int | None = None,
) -> _F32: ...

@final
class CaptureReader:
    def __new__(
        cls,
        path: _Path,
        description: RadarDescription,
        *,
        format: str = "bin",
        packet_bytes: int | None = None,
    ) -> CaptureReader: ...
    def __iter__(self) -> CaptureReader: ...
    def __next__(self) -> npt.NDArray[np.complex64]: ...
