"""Type stubs of the samatcher package (see samatcher/__init__.py for the docstrings)."""

import os
from typing import Any, Dict, List, Optional, Tuple, TypedDict, Union

import numpy as np
import numpy.typing as npt

__version__: str

PathLike = Union[str, bytes, os.PathLike]

class Scores(TypedDict):
    iou_pred: List[float]
    mask_token: int
    iou_selected: float
    stability: float
    object_score: Optional[float]

class Timings(TypedDict):
    decode_ms: float
    preprocess_ms: float
    upload_ms: float
    forward_ms: float
    embed_ms: float
    pair_ms: float
    postprocess_ms: float
    total_ms: float

class ForwardOutput(TypedDict):
    masks: npt.NDArray[np.float32]
    boxes0: npt.NDArray[np.float32]
    boxes1: npt.NDArray[np.float32]

class CovisResult:
    """The co-visible regions of one image pair."""

    mask0: npt.NDArray[np.uint8]
    mask1: npt.NDArray[np.uint8]
    box0: npt.NDArray[np.float32]
    box1: npt.NDArray[np.float32]
    refined_box0: npt.NDArray[np.float32]
    refined_box1: npt.NDArray[np.float32]
    box_input0: npt.NDArray[np.float32]
    box_input1: npt.NDArray[np.float32]
    scores: Tuple[Scores, Scores]
    degenerate: bool
    degenerate_reason: Optional[str]
    timings: Timings

class Embedding:
    """An image's pair-independent features (Model.embed); opaque, pairs with Model.covis_pair."""

    @property
    def key(self) -> Dict[str, Any]: ...
    @property
    def nbytes(self) -> int: ...
    def save(self, path: PathLike) -> None:
        """Writes it as a safetensors file (atomically), as `samatcher embed` writes entries."""
        ...
    @classmethod
    def load(cls, model: "Model", path: PathLike) -> "Embedding":
        """Reads an embedding file made by `model` (ValueError naming what differs otherwise)."""
        ...

class Model:
    """A SAMatcher model loaded on one device ("auto", "gpu", "gpu:INDEX", "gpu:NAME", "cpu")."""

    def __init__(
        self,
        path: PathLike,
        config: Union[None, Dict[str, Any], str, os.PathLike] = None,
        device: str = "auto",
        precision: Optional[str] = None,
    ) -> None: ...
    @property
    def backend(self) -> str: ...
    @property
    def precision(self) -> str: ...
    @property
    def adapter(self) -> str: ...
    @property
    def image_size(self) -> int: ...
    @property
    def info(self) -> Dict[str, Any]: ...
    def forward(self, img0: npt.ArrayLike, img1: npt.ArrayLike) -> ForwardOutput:
        """The raw model: (B,3,S,S) or (3,S,S) float32 in; masks (B,2,S/4,S/4), boxes0/1 (B,4).

        At most the image decoder's pixel limit per view and call (B*S*S; ValueError naming it
        beyond; split a large batch over calls to bound memory); MemoryError if a copy of
        the input does not fit in memory."""
        ...
    def covis(
        self,
        img0: Union[PathLike, npt.NDArray[np.uint8]],
        img1: Union[PathLike, npt.NDArray[np.uint8]],
        bgr: bool = False,
        stride: int = 1,
    ) -> CovisResult:
        """The image pipeline of `samatcher covis` on two paths or (H,W,3) uint8 arrays.

        An array has at most the image decoder's pixel limit (ValueError naming it beyond);
        MemoryError if its copy does not fit in memory."""
        ...

    def embed(
        self,
        image: Union[PathLike, npt.NDArray[np.uint8]],
        bgr: bool = False,
        stride: int = 1,
    ) -> Embedding:
        """One image's trunk + neck (a path, keyed by its content hash, or an (H,W,3) uint8
        array); bgr and stride are part of its key."""
        ...
    def covis_pair(
        self, e0: Embedding, e1: Embedding, bgr: bool = False, stride: int = 1
    ) -> CovisResult:
        """The pair step on two embeddings of this model: the CovisResult covis gives."""
        ...
    def load_embedding(self, path: PathLike) -> Embedding: ...

def adapters() -> List[Dict[str, Any]]:
    """The GPU adapters that enumerate."""
    ...

def convert(
    sam2: PathLike,
    samatcher_ckpt: PathLike,
    out: PathLike,
    dtype: str = "f32",
    config: Optional[PathLike] = None,
    keep_all: bool = False,
) -> str:
    """Converts the official checkpoints into one safetensors model file."""
    ...
