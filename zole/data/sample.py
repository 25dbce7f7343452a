"""The sample contract shared by every dataset in ``zole.data``.

``dataset[i]`` is a dict:

===========  =====================================================================
``left``     uint8 numpy H x W x 3, BGR (as OpenCV reads it)
``right``    uint8 numpy H x W x 3, BGR, same size
``disp``     float32 numpy H x W, POSITIVE left-view disparity in pixels
             (a left pixel at x matches the right pixel at x - disp); NaN = invalid;
             or ``None`` when the dataset has no ground truth or hides it
``name``     str, unique within the dataset
``domain``   ``"synthetic"`` (source domain, ground truth used by the L1 loss with weight tau)
             or ``"target"`` (domain pairs of Algorithm 1, no ground truth reaches training)
===========  =====================================================================
"""
import numpy as np

DOMAIN_SYNTHETIC = "synthetic"
DOMAIN_TARGET = "target"
DOMAINS = (DOMAIN_SYNTHETIC, DOMAIN_TARGET)


def check_domain(domain: str) -> str:
    if domain not in DOMAINS:
        raise ValueError(f"domain must be one of {DOMAINS}, got {domain!r}")
    return domain


def make_sample(left: np.ndarray, right: np.ndarray, disp, name: str, domain: str) -> dict:
    """Check the pieces of one sample against the contract and return the sample dict.

    ``disp`` of a floating dtype is converted to float32; anything else that breaks the
    contract raises ValueError naming the sample and the offending shape or dtype.
    """
    if not isinstance(name, str):
        raise ValueError(f"sample name must be a str, got {type(name).__name__}")
    for view, image in (("left", left), ("right", right)):
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            raise ValueError(f"{name}: {view} must be a uint8 numpy array, got "
                             f"{getattr(image, 'dtype', type(image).__name__)}")
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"{name}: {view} must be H x W x 3 (BGR), got shape {image.shape}")
    if left.shape != right.shape:
        raise ValueError(f"{name}: left {left.shape} and right {right.shape} differ in size")
    if disp is not None:
        if not isinstance(disp, np.ndarray) or not np.issubdtype(disp.dtype, np.floating):
            raise ValueError(f"{name}: disp must be a float numpy array or None, got "
                             f"{getattr(disp, 'dtype', type(disp).__name__)}")
        if disp.shape != left.shape[:2]:
            raise ValueError(f"{name}: disp shape {disp.shape} does not match image "
                             f"{left.shape[:2]}")
        disp = disp.astype(np.float32, copy=False)
    return {"left": left, "right": right, "disp": disp, "name": name,
            "domain": check_domain(domain)}


def without_ground_truth(sample: dict, domain: str = None) -> dict:
    """Copy of ``sample`` with ``disp=None`` (and optionally another domain)."""
    out = dict(sample)
    out["disp"] = None
    if domain is not None:
        out["domain"] = check_domain(domain)
    return out
