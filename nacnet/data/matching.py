"""SIFT nearest-neighbour matching: the one implementation shared by training, benchmarks and
the user API (``nacnet.match_images``).

Protocol (the lineage's, as in OANet's data dump and the paper's YFCC/SUN3D SIFT inputs):

- grayscale image read as ``cv2.imread`` reads it (EXIF orientation applied, alpha dropped);
- OpenCV SIFT, ``cv2.SIFT_create(nfeatures=max_keypoints, contrastThreshold=1e-5)``, at most
  ``max_keypoints`` keypoints (the strongest by response), plain SIFT descriptors (no RootSIFT);
- every image-0 keypoint is matched to its L2 nearest neighbour among the image-1 descriptors,
  **without any filtering**; each match carries its Lowe ratio ``d1 / d2`` and whether it is a
  mutual nearest neighbour, so a consumer can filter (e.g. ``ratios < 0.8``) or not.

Coordinates: keypoints are in pixels of the *original* image, OpenCV convention (integer
coordinates at pixel centres), ``(x, y) = (column, row)``. Images whose long side exceeds
``max_size`` are downscaled (``cv2.INTER_AREA``) before detection and the keypoints are mapped
back, so they always refer to the image as stored on disk.

Features per image and matches per pair are cached on disk (see :mod:`nacnet.data.cache`) when
the images are given as file paths; the cache key holds the file's content hash, the parameters
and the OpenCV version, so a changed file or setting is never served stale.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from nacnet.data.cache import cache_root, entry_path, file_digest, hash_key, load_npz, save_npz

DEFAULT_MAX_KEYPOINTS = 2000  # SIFT-2000, the lineage's setting
MAX_IMAGE_SIZE = 4096  # long side (px) above which images are downscaled before SIFT
SIFT_CONTRAST_THRESHOLD = 1e-5  # OANet's dump setting (OpenCV default is 0.04)
_CACHE_VERSION = 1  # bump when what is cached, or how it is computed, changes
_CACHE_NAMESPACE = "sift"

ImageInput = str | os.PathLike | np.ndarray
ColorOrder = Literal["bgr", "rgb"]


# --------------------------------------------------------------------------------------------
# images


def _check_max_size(max_size: int | None) -> None:
    if max_size is not None and (
        isinstance(max_size, bool) or not isinstance(max_size, (int, np.integer)) or max_size < 1
    ):
        raise ValueError(f"max_size: expected a positive integer (long side in px) or None, got {max_size!r}")


def _read_file(path: Path) -> np.ndarray:
    if not path.exists():
        raise FileNotFoundError(f"image not found: {path}")
    if not path.is_file():
        raise ValueError(f"image path is not a file: {path}")
    data = path.read_bytes()
    if len(data) == 0:
        raise ValueError(f"image file is empty: {path}")
    buf = np.frombuffer(data, dtype=np.uint8)
    # the flags of cv2.imread's default reading (EXIF orientation applied) but keeping 16-bit depth;
    # the codecs' own messages (libpng, libjpeg, libtiff, OpenCV's log) are captured, so that a
    # bad file gives one error, not extra lines on stderr
    with _captured_stderr() as chatter:
        img = cv2.imdecode(buf, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    text = "".join(chatter)
    if img is None:
        fmt = next((name for sig, name in _SIGNATURES if data.startswith(sig)), None)
        what = (
            f"corrupt or truncated {fmt} file"
            if fmt
            else "could not decode image (not an image, unsupported format or corrupt)"
        )
        detail = _codec_message(text)
        raise ValueError(f"{what}: {path}" + (f" ({detail})" if detail else ""))
    if data[:2] == b"\xff\xd8":
        # OpenCV's JPEG decoder fills a truncated file with grey and only prints a warning;
        # PIL raises on it, so use it to verify the entropy-coded data is complete.
        _verify_jpeg(path)
    if text:  # a readable image with codec warnings: pass them on as before
        try:
            os.write(2, text.encode("utf-8", "replace"))
        except OSError:
            pass
    return img


# leading bytes of the formats OpenCV reads, to name the format of a file it cannot decode
_SIGNATURES = (
    (b"\xff\xd8", "JPEG"),
    (b"\x89PNG\r\n\x1a\n", "PNG"),
    (b"II*\x00", "TIFF"),
    (b"MM\x00*", "TIFF"),
    (b"BM", "BMP"),
    (b"RIFF", "WebP"),
    (b"\x00\x00\x00\x0cjP  ", "JPEG 2000"),
    (b"\xffO\xffQ", "JPEG 2000"),
)


@contextlib.contextmanager
def _captured_stderr() -> Iterator[list[str]]:
    """Redirect file descriptor 2 (where C libraries write) to a temporary file for the block;
    the captured text is appended to the yielded list on exit. Without a usable fd 2, nothing
    is captured."""
    out: list[str] = []
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):
        yield out
        return
    try:
        with tempfile.TemporaryFile() as tmp:
            os.dup2(tmp.fileno(), 2)
            try:
                yield out
            finally:
                os.dup2(saved, 2)
                tmp.seek(0)
                out.append(tmp.read().decode("utf-8", "replace"))
    finally:
        os.close(saved)


def _codec_message(text: str) -> str:
    """The first message of a codec's stderr output, without OpenCV's log prefix, shortened."""
    for line in text.splitlines():
        line = re.sub(r"^\[\s*\w+:\d+@[\d.]+\]\s+global\s+\S+\s+\S+\s+", "", line.strip())
        line = re.sub(r"^.*\berror: \(-?\d+:[^)]*\)\s*", "", line)
        if line:
            return line if len(line) <= 160 else line[:157] + "..."
    return ""


def _verify_jpeg(path: Path) -> None:
    from PIL import Image, ImageFile

    if getattr(ImageFile, "LOAD_TRUNCATED_IMAGES", False):
        return  # the user asked PIL to accept truncated files; nothing to check with
    try:
        with Image.open(path) as im:
            im.load()
    except (OSError, SyntaxError, ValueError) as exc:
        raise ValueError(f"corrupt or truncated JPEG: {path} ({exc})") from exc


def _to_gray_uint8(img: np.ndarray, color_order: ColorOrder, what: str) -> np.ndarray:
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise ValueError(
            f"{what}: expected an image of shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {img.shape}"
        )
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise ValueError(f"{what}: image has zero size {img.shape[:2]}")
    if img.dtype == np.uint8:
        pass
    elif img.dtype == np.uint16:
        pass  # colour-converted below, then scaled to 8 bit
    elif img.dtype in (np.float32, np.float64):
        if not np.isfinite(img).all():
            raise ValueError(f"{what}: floating-point image has non-finite values")
        if img.min() < 0.0 or img.max() > 1.0:
            raise ValueError(
                f"{what}: floating-point images must hold values in [0, 1]; "
                f"got range [{img.min()}, {img.max()}] (convert to uint8 first)"
            )
        img = img.astype(np.float32)
    else:
        raise ValueError(f"{what}: unsupported image dtype {img.dtype} (expected uint8, uint16 or float in [0, 1])")
    if color_order not in ("bgr", "rgb"):
        raise ValueError(f"color_order: expected 'bgr' or 'rgb', got {color_order!r}")
    if img.ndim == 3:
        code = {
            ("bgr", 3): cv2.COLOR_BGR2GRAY,
            ("rgb", 3): cv2.COLOR_RGB2GRAY,
            ("bgr", 4): cv2.COLOR_BGRA2GRAY,
            ("rgb", 4): cv2.COLOR_RGBA2GRAY,
        }[(color_order, img.shape[2])]
        img = cv2.cvtColor(np.ascontiguousarray(img), code)
    if img.dtype == np.uint16:
        img = np.round(img.astype(np.float32) * (255.0 / 65535.0)).astype(np.uint8)
    elif img.dtype == np.float32:
        img = np.round(img * 255.0).astype(np.uint8)
    return np.ascontiguousarray(img)


def load_image(
    image: ImageInput,
    max_size: int | None = MAX_IMAGE_SIZE,
    *,
    color_order: ColorOrder = "bgr",
) -> tuple[np.ndarray, np.ndarray]:
    """Read an image as 8-bit grayscale, downscaled if its long side exceeds ``max_size``.

    Args:
        image: a file path (any format OpenCV reads; 8/16-bit, gray, RGB, RGBA; EXIF orientation
            applied as ``cv2.imread`` does) or an array ``(H, W)``, ``(H, W, 1)``, ``(H, W, 3)``
            or ``(H, W, 4)`` of dtype uint8, uint16 or float in [0, 1].
        max_size: images with ``max(H, W) > max_size`` are resized with ``cv2.INTER_AREA`` so
            that the long side is ``max_size``; ``None`` never resizes.
        color_order: channel order of 3/4-channel *arrays* (files are always decoded as BGR).

    Returns:
        ``(gray, scale)``: ``gray (H', W')`` uint8 and ``scale (2,)`` float64, the per-axis
        factor ``(W / W', H / H')`` (1 when not resized). A point ``k`` of ``gray`` (OpenCV
        pixel-centre convention) is at ``(k + 0.5) * scale - 0.5`` in the original image, whose
        size is ``round(scale * (W', H'))``.

    Raises:
        FileNotFoundError: the path does not exist.
        ValueError: empty, truncated or undecodable file, zero-size image, unsupported dtype or
            channel count.
    """
    _check_max_size(max_size)
    if isinstance(image, np.ndarray):
        gray = _to_gray_uint8(image, color_order, "image array")
    elif isinstance(image, (str, os.PathLike)):
        path = Path(image)
        gray = _to_gray_uint8(_read_file(path), "bgr", f"image {path}")
    else:
        raise ValueError(f"image: expected a file path or a numpy array, got {type(image).__name__}")
    h, w = gray.shape
    scale = np.ones(2, dtype=np.float64)
    if max_size is not None and max(h, w) > max_size:
        s = max_size / max(h, w)
        nw, nh = max(1, int(round(w * s))), max(1, int(round(h * s)))
        gray = cv2.resize(gray, (nw, nh), interpolation=cv2.INTER_AREA)
        scale = np.array([w / nw, h / nh], dtype=np.float64)
    return gray, scale


# --------------------------------------------------------------------------------------------
# features and matching


def _check_max_keypoints(max_keypoints: int) -> None:
    if isinstance(max_keypoints, bool) or not isinstance(max_keypoints, (int, np.integer)) or max_keypoints < 1:
        raise ValueError(f"max_keypoints: expected a positive integer, got {max_keypoints!r}")


def detect_sift(gray: np.ndarray, max_keypoints: int = DEFAULT_MAX_KEYPOINTS) -> tuple[np.ndarray, np.ndarray]:
    """Detect and describe SIFT keypoints (lineage protocol, see module docstring).

    Args:
        gray: ``(H, W)`` uint8 grayscale image.
        max_keypoints: keep at most this many, the strongest by detector response.

    Returns:
        ``kpts (N, 2)`` float32 pixel coordinates ``(x, y)`` of ``gray`` (OpenCV convention) and
        ``descriptors (N, 128)`` float32 (OpenCV's SIFT scale, norm about 512), ``N <= max_keypoints``,
        sorted by decreasing response (ties broken by position, size, angle, so the result does
        not depend on OpenCV's thread scheduling). ``N`` may be 0.
    """
    _check_max_keypoints(max_keypoints)
    if not isinstance(gray, np.ndarray) or gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(
            "gray: expected a (H, W) uint8 array, got "
            + (f"{gray.dtype} array of shape {gray.shape}" if isinstance(gray, np.ndarray) else type(gray).__name__)
        )
    if gray.shape[0] == 0 or gray.shape[1] == 0:
        raise ValueError(f"gray: image has zero size {gray.shape}")
    sift = cv2.SIFT_create(nfeatures=int(max_keypoints), contrastThreshold=SIFT_CONTRAST_THRESHOLD)
    keypoints, desc = sift.detectAndCompute(np.ascontiguousarray(gray), None)
    if len(keypoints) == 0 or desc is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
    attrs = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response) for k in keypoints], dtype=np.float64)
    # strongest first; lexsort's last key is the primary one
    order = np.lexsort((attrs[:, 3], attrs[:, 2], attrs[:, 0], attrs[:, 1], -attrs[:, 4]))[:max_keypoints]
    return attrs[order, :2].astype(np.float32), np.ascontiguousarray(desc[order], dtype=np.float32)


def _check_desc(desc: Any, name: str) -> np.ndarray:
    d = np.asarray(desc)
    if d.ndim != 2 or not (np.issubdtype(d.dtype, np.integer) or np.issubdtype(d.dtype, np.floating)):
        raise ValueError(f"{name}: expected a numeric (N, D) array, got shape {d.shape} dtype {d.dtype}")
    d = d.astype(np.float64)
    if not np.isfinite(d).all():
        raise ValueError(f"{name}: descriptors must be finite")
    return d


def _exact_in_float32(d0: np.ndarray, d1: np.ndarray) -> bool:
    """True when all dot products are exact in float32: integer entries with every partial sum
    below 2**24 (the case for OpenCV SIFT descriptors, integers in [0, 255], D = 128)."""
    m = max(np.abs(d0).max(initial=0.0), np.abs(d1).max(initial=0.0))
    return d0.shape[1] * m * m < 2.0**24 and np.array_equal(d0, np.round(d0)) and np.array_equal(d1, np.round(d1))


def _nearest(
    q: np.ndarray, db: np.ndarray, chunk: int, second: bool, f32: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """For each row of ``q``: index of the nearest row of ``db`` (lowest on ties), its squared L2
    distance and (if ``second``) the second-smallest squared distance (inf if ``len(db) < 2``)."""
    n = q.shape[0]
    sq_q = np.einsum("ij,ij->i", q, q)
    sq_db = np.einsum("ij,ij->i", db, db)
    qm, dbm = (q.astype(np.float32), db.astype(np.float32)) if f32 else (q, db)
    arg = np.empty(n, np.int64)
    best = np.empty(n, np.float64)
    nxt = np.empty(n, np.float64) if second else None
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        # squared distance minus the row constant |q|^2 (which does not change the ranking)
        dist = sq_db[None, :] - 2.0 * (qm[s:e] @ dbm.T).astype(np.float64)
        rows = np.arange(e - s)
        a = dist.argmin(axis=1)
        arg[s:e] = a
        best[s:e] = dist[rows, a]
        if second:
            dist[rows, a] = np.inf
            nxt[s:e] = dist.min(axis=1) if db.shape[0] >= 2 else np.inf
    best = np.maximum(best + sq_q, 0.0)
    if second:
        nxt = np.maximum(nxt + sq_q, 0.0)
    return arg, best, nxt


def match_descriptors(
    desc0: np.ndarray, desc1: np.ndarray, chunk_size: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest-neighbour matching of ``desc0`` into ``desc1`` (L2), no filtering.

    Args:
        desc0: ``(N0, D)`` descriptors of image 0.
        desc1: ``(N1, D)`` descriptors of image 1.
        chunk_size: query rows per distance block (default: blocks of about 64 MB).

    Returns:
        ``idx1 (N0,)`` int64: index of the nearest image-1 descriptor (lowest index on ties);
        ``ratios (N0,)`` float32: Lowe ratio ``d1 / d2`` of the nearest and second-nearest L2
        distances (1.0 when ``N1 < 2`` or both distances are 0);
        ``mutual (N0,)`` bool: image-0 keypoint ``i`` is also the nearest neighbour of
        ``idx1[i]`` among the image-0 descriptors. All three are empty when ``N0 == 0`` or
        ``N1 == 0``.

    Distances are computed in float64 (dot products in float32 only when that is exact, as for
    OpenCV's integer-valued SIFT descriptors), so the result equals brute-force matching.
    """
    d0 = _check_desc(desc0, "desc0")
    d1 = _check_desc(desc1, "desc1")
    if d0.shape[1] != d1.shape[1]:
        raise ValueError(f"desc0 and desc1 must have the same dimension, got {d0.shape[1]} and {d1.shape[1]}")
    n0, n1 = d0.shape[0], d1.shape[0]
    if n0 == 0 or n1 == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, bool)
    if chunk_size is not None and (
        isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1
    ):
        raise ValueError(f"chunk_size: expected a positive integer or None, got {chunk_size!r}")
    f32 = _exact_in_float32(d0, d1)
    idx1, best, second = _nearest(d0, d1, chunk_size or max(1, (1 << 23) // n1), True, f32)
    idx0, _, _ = _nearest(d1, d0, chunk_size or max(1, (1 << 23) // n0), False, f32)
    ratios = np.ones(n0, np.float64)
    ok = np.isfinite(second) & (second > 0)
    ratios[ok] = np.sqrt(best[ok]) / np.sqrt(second[ok])
    mutual = idx0[idx1] == np.arange(n0)
    return idx1, ratios.astype(np.float32), mutual


# --------------------------------------------------------------------------------------------
# images -> matches, with the disk cache


def _feature_key(image: ImageInput, max_keypoints: int, max_size: int | None) -> str | None:
    """Cache key of an image file's features (content hash + settings); ``None`` for arrays."""
    if not isinstance(image, (str, os.PathLike)):
        return None
    path = Path(image)
    if not path.exists():
        raise FileNotFoundError(f"image not found: {path}")
    if not path.is_file():
        raise ValueError(f"image path is not a file: {path}")
    return hash_key(
        "features",
        _CACHE_VERSION,
        cv2.__version__,
        SIFT_CONTRAST_THRESHOLD,
        int(max_keypoints),
        max_size,
        file_digest(path),
    )


def _image_features(
    image: ImageInput,
    max_keypoints: int,
    max_size: int | None,
    color_order: ColorOrder,
    root: Path | None,
    key: str | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(kpts (N, 2) original px, desc (N, 128) float32, size (2,) int64 (w, h))``, from the
    cache when ``root`` and ``key`` are given and the entry exists (else computed and stored)."""
    path = entry_path(root, f"{_CACHE_NAMESPACE}/features", key) if root is not None and key is not None else None
    if path is not None:
        hit = load_npz(path)
        if hit is not None and {"kpts", "desc", "size"} <= set(hit):
            return hit["kpts"].astype(np.float32), hit["desc"].astype(np.float32), hit["size"].astype(np.int64)
    gray, scale = load_image(image, max_size, color_order=color_order)
    kpts, desc = detect_sift(gray, max_keypoints)
    if np.any(scale != 1.0):
        kpts = ((kpts.astype(np.float64) + 0.5) * scale - 0.5).astype(np.float32)
    size = np.round(scale * np.array([gray.shape[1], gray.shape[0]])).astype(np.int64)
    if path is not None:
        # SIFT descriptors are integers in [0, 255]: store them as uint8 when that is lossless
        lossless = desc.size == 0 or (desc.min() >= 0 and desc.max() <= 255 and np.array_equal(desc, np.round(desc)))
        save_npz(path, {"kpts": kpts, "desc": desc.astype(np.uint8) if lossless else desc, "size": size})
    return kpts, desc, size


_MATCH_KEYS = ("kpts0", "kpts1", "ratios", "mutual", "image_size0", "image_size1")


def extract_features(
    image: ImageInput,
    max_keypoints: int = DEFAULT_MAX_KEYPOINTS,
    *,
    max_size: int | None = MAX_IMAGE_SIZE,
    cache: bool = True,
    cache_dir: str | os.PathLike | None = None,
    color_order: ColorOrder = "bgr",
) -> dict[str, np.ndarray]:
    """SIFT features of one image (what :func:`match_images` uses), cached on disk for paths.

    Returns ``kpts (N, 2)`` float32 pixel coordinates of the original image (OpenCV
    convention), ``descriptors (N, 128)`` float32, ``image_size (2,)`` int64 ``(width, height)``.
    Arguments as in :func:`match_images`.
    """
    _check_max_keypoints(max_keypoints)
    _check_max_size(max_size)
    root = cache_root(cache_dir) if cache else None
    key = _feature_key(image, max_keypoints, max_size) if root is not None else None
    kpts, desc, size = _image_features(image, max_keypoints, max_size, color_order, root, key)
    return {"kpts": kpts, "descriptors": desc, "image_size": size}


def match_images(
    img0: ImageInput,
    img1: ImageInput,
    max_keypoints: int = DEFAULT_MAX_KEYPOINTS,
    *,
    max_size: int | None = MAX_IMAGE_SIZE,
    cache: bool = True,
    cache_dir: str | os.PathLike | None = None,
    color_order: ColorOrder = "bgr",
) -> dict[str, np.ndarray]:
    """SIFT nearest-neighbour matches between two images (the lineage protocol, unfiltered).

    Every SIFT keypoint of image 0 is matched to its L2-nearest descriptor in image 1; nothing is
    filtered, so outliers are typically 50-95% of the matches. Filter with the returned
    ``ratios`` (e.g. ``ratios < 0.8``) or ``mutual`` if a classical pipeline needs it.

    Args:
        img0, img1: file paths or arrays (``(H, W)`` gray or ``(H, W, 3/4)`` colour, uint8 /
            uint16 / float in [0, 1]); see :func:`load_image`.
        max_keypoints: SIFT keypoints per image (the strongest; lineage: 2000).
        max_size: long side (px) above which an image is downscaled before SIFT; keypoints are
            still returned in original pixels. ``None``: never.
        cache: cache features (per image) and matches (per pair) on disk; only for file paths.
        cache_dir: cache root (default ``$NACNET_CACHE`` or ``~/.cache/nacnet``).
        color_order: channel order of colour *arrays*, ``"bgr"`` (OpenCV) or ``"rgb"``.

    Returns:
        dict of numpy arrays, ``N`` = number of image-0 keypoints (0 if either image has none):

        - ``kpts0 (N, 2)``, ``kpts1 (N, 2)`` float32: matched pixel coordinates ``(x, y)`` in the
          original images, OpenCV convention (integer coordinates at pixel centres);
        - ``ratios (N,)`` float32: Lowe ratio ``d1 / d2`` (1.0 when image 1 has < 2 keypoints);
        - ``mutual (N,)`` bool: mutual nearest neighbour;
        - ``image_size0``, ``image_size1`` ``(2,)`` int64: ``(width, height)`` in pixels.

    Raises:
        FileNotFoundError / ValueError: missing or unreadable image, bad arguments.
    """
    _check_max_keypoints(max_keypoints)
    _check_max_size(max_size)
    root = cache_root(cache_dir) if cache else None
    key0 = _feature_key(img0, max_keypoints, max_size) if root is not None else None
    key1 = _feature_key(img1, max_keypoints, max_size) if root is not None else None
    pair_path = None
    if key0 is not None and key1 is not None:
        pair_path = entry_path(root, f"{_CACHE_NAMESPACE}/matches", hash_key("matches", _CACHE_VERSION, key0, key1))
        hit = load_npz(pair_path)
        if hit is not None and set(_MATCH_KEYS) <= set(hit):
            return {k: hit[k] for k in _MATCH_KEYS}
    k0, dsc0, size0 = _image_features(img0, max_keypoints, max_size, color_order, root, key0)
    k1, dsc1, size1 = _image_features(img1, max_keypoints, max_size, color_order, root, key1)
    idx1, ratios, mutual = match_descriptors(dsc0, dsc1)
    n = idx1.shape[0]
    out = {
        "kpts0": np.ascontiguousarray(k0[:n], dtype=np.float32) if n else np.zeros((0, 2), np.float32),
        "kpts1": np.ascontiguousarray(k1[idx1], dtype=np.float32) if n else np.zeros((0, 2), np.float32),
        "ratios": ratios,
        "mutual": mutual,
        "image_size0": size0,
        "image_size1": size1,
    }
    if pair_path is not None:
        save_npz(pair_path, out)
    return out
