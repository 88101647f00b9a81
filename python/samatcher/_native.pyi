"""The extension module behind samatcher (raw bytes + shapes; use the samatcher package)."""

from typing import Any, Dict, List, Optional, Tuple

__version__: str

class Model:
    def __init__(
        self,
        path: str,
        config_json: Optional[str] = None,
        config_path: Optional[str] = None,
        device: str = "auto",
        precision: Optional[str] = None,
    ) -> None: ...
    backend: str
    precision: str
    adapter: str
    image_size: int
    info_json: str
    def forward(
        self, img0: bytes, img1: bytes, shape0: List[int], shape1: List[int]
    ) -> Tuple[bytearray, List[int], bytearray, bytearray, List[int], float]:
        """Little-endian float32 bytes + shapes in, (masks, masks shape, boxes0, boxes1, boxes
        shape, engine ms) out. A shape beyond the pixel limit (MAX_PIXELS pixels of 3 channels
        per view and call) or not matching its buffer: ValueError, checked before anything is
        allocated; a copy that does not fit: MemoryError."""
        ...
    def covis_rgb8(
        self, rgb0: bytes, w0: int, h0: int, rgb1: bytes, w1: int, h1: int, bgr: bool, stride: int
    ) -> Dict[str, Any]:
        """w*h beyond the pixel limit or a buffer not of w*h*3 bytes: ValueError, checked before
        anything is allocated; a copy that does not fit: MemoryError."""
        ...
    def covis_paths(self, path0: str, path1: str, bgr: bool, stride: int) -> Dict[str, Any]: ...
    def embed_rgb8(self, rgb: bytes, w: int, h: int, bgr: bool, stride: int) -> Embedding: ...
    def embed_path(self, path: str, bgr: bool, stride: int) -> Embedding: ...
    def covis_embedded(self, e0: Embedding, e1: Embedding, bgr: bool, stride: int) -> Dict[str, Any]: ...
    def save_embedding(self, e: Embedding, path: str) -> None: ...
    def load_embedding(self, path: str) -> Embedding: ...

class Embedding:
    key_json: str
    nbytes: int

def adapters_json() -> str: ...
def convert(
    sam2: str, samatcher_ckpt: str, out: str, dtype: str = "f32",
    config: Optional[str] = None, keep_all: bool = False,
) -> Tuple[str, List[str]]: ...
