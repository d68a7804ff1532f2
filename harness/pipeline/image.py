"""Image input: decode a file to (H, W, 3) uint8 RGB, hardened against odd and hostile files
(``tests/reliability/test_fuzz_images.py``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from models.errors import BadInput

IMAGE_FORMATS = ("PNG", "JPEG", "BMP", "GIF", "TIFF", "WEBP", "PPM")    # PIL decoders tried (JPEG covers MPO)
MAX_PIXELS = 1 << 26                  # 8192 x 8192; a larger declared size is refused before decoding


def load_image(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB. Grayscale, palette, RGBA (alpha dropped), CMYK and 16-bit images are
    converted; missing, empty, truncated, non-image, too large (declared size over ``MAX_PIXELS``,
    e.g. a decompression bomb) and too small files, and float images with NaN/inf, raise BadInput
    naming the file. Only ``IMAGE_FORMATS`` are decoded (no EPS/Ghostscript or other exotic
    decoders); PIL's warnings about odd files are silenced, the file either loads or is refused."""
    import warnings

    from PIL import Image, UnidentifiedImageError
    p = Path(path)
    try:
        if not p.exists():
            raise BadInput(f"{p}: image file not found")
        if p.is_dir():
            raise BadInput(f"{p}: is a directory, not an image file")
        if not p.is_file():
            raise BadInput(f"{p}: not a regular file")           # a FIFO would block, a device never end
        if p.stat().st_size == 0:
            raise BadInput(f"{p}: empty file")
    except OSError as e:                                           # e.g. a name too long
        raise BadInput(f"{p}: cannot access ({e.strerror or e})") from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")                 # DecompressionBombWarning, corrupt EXIF, ...
            with Image.open(p, formats=IMAGE_FORMATS) as im:
                w, h = im.size
                if w * h > MAX_PIXELS:
                    raise BadInput(f"{p}: image too large ({w}x{h} px declared, limit {MAX_PIXELS} px)")
                im.load()
                return to_rgb8(im, str(p))
    except BadInput:
        raise
    except Image.DecompressionBombError:                    # PIL refuses in open() above 2x its own limit
        raise BadInput(f"{p}: image too large (declared size over {2 * Image.MAX_IMAGE_PIXELS} px)") from None
    except UnidentifiedImageError:
        raise BadInput(f"{p}: not an image file blendbench can read (format not recognized or not one of "
                       f"{'/'.join(IMAGE_FORMATS)}, or a pixel type PIL cannot decode, e.g. float RGB)") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise BadInput(f"{p}: unreadable or truncated image ({e})") from None


def to_rgb8(im, name: str = "image") -> np.ndarray:
    """A PIL image of any common mode as (H, W, 3) uint8 RGB."""
    if im.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(im, np.float64)
        if not np.isfinite(a).all():
            raise BadInput(f"{name}: float pixels include NaN or infinity")
        top = 65535.0 if im.mode.startswith("I;16") or a.max() > 255 else 255.0
        if im.mode == "F" and a.max() <= 1.0:
            top = 1.0
        a = np.clip(a / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        rgb = np.repeat(a[..., None], 3, -1)
    else:
        rgb = np.asarray(im.convert("RGB"), np.uint8)
    return check_image(rgb, name)


def check_image(img: np.ndarray, name: str = "image") -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, -1)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise BadInput(f"{name}: expected an (H, W, 3) RGB image, got shape {a.shape}")
    if a.dtype == np.uint16:
        a = (a.astype(np.float64) / 257.0 + 0.5).astype(np.uint8)
    if a.dtype != np.uint8:
        raise BadInput(f"{name}: expected uint8 (or uint16) pixels, got {a.dtype}")
    if min(a.shape[:2]) < 16:
        raise BadInput(f"{name}: image too small ({a.shape[1]}x{a.shape[0]} px, need at least 16x16)")
    return np.ascontiguousarray(a[..., :3])
