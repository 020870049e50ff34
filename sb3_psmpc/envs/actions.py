"""What our envs' ``step`` does with the action it is given, shared by both envs."""

import numpy as np
from numpy.typing import NDArray


def clipped_action(action: object, low: NDArray[np.float64], high: NDArray[np.float64]) -> NDArray[np.float64]:
    """``action`` as float64, clipped to ``[low, high]``.

    :raises ValueError: when its shape is not the action space's: clipping first would broadcast a scalar or a
        ``(1,)`` action onto every actuator, and MuJoCo's own shape check would never see it
    """
    array = np.asarray(action, dtype=np.float64)
    if array.shape != low.shape:
        raise ValueError(f"Action dimension mismatch: expected shape {low.shape}, got {array.shape}")
    return np.clip(array, low, high)
