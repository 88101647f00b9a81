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
    ) -> Tuple[bytearray, List[int], bytearray, bytearray, List[int], float]: ...
    def covis_rgb8(
        self, rgb0: bytes, w0: int, h0: int, rgb1: bytes, w1: int, h1: int, bgr: bool, stride: int
    ) -> Dict[str, Any]: ...
    def covis_paths(self, path0: str, path1: str, bgr: bool, stride: int) -> Dict[str, Any]: ...

def adapters_json() -> str: ...
def convert(
    sam2: str, samatcher_ckpt: str, out: str, dtype: str = "f32",
    config: Optional[str] = None, keep_all: bool = False,
) -> Tuple[str, List[str]]: ...
