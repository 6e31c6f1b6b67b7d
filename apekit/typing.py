"""Array type aliases used across apekit (in the spirit of ``av2.utils.typing``)."""

from __future__ import annotations

import os
from typing import Any, Dict, Union

import numpy as np
import numpy.typing as npt

NDArrayFloat = npt.NDArray[np.floating]
NDArrayFloat32 = npt.NDArray[np.float32]
NDArrayInt = npt.NDArray[np.integer]
NDArrayBool = npt.NDArray[np.bool_]

#: A UniTraj-format batch: ``{"batch_size": int, "input_dict": {...}}`` (see ``apekit.data.batch``).
Batch = Dict[str, Any]
PathLike = Union[str, os.PathLike]
