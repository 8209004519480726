"""The host's mask cleaning (host/src/perception.rs) in numpy, for a user who feeds the
PyTorch reference (must_ref.py) from a real camera: the model was trained and is run on
cleaned images, so raw ones must be cleaned the same way first.

    from perception import clean
    image = clean(image)   # uint8 [2, 48, 60]: height, class mask

`python3 perception.py IN OUT` cleans the safetensors stack `images` [N, 2, 48, 60] of IN
into OUT (the parity test, tests/tests/perception.rs).
"""
import sys

import numpy as np

BACKGROUND, OBJECT, TOOL = 0, 1, 2
SPECK = 3
MIN_OBJECT_MM = 15.0
SIMILAR_MM = 25.0
WALL_BORDER = 3
MAX_HEIGHT = 0.4


def units(mm):
    return np.float32(mm) * np.float32(255.0) / (np.float32(MAX_HEIGHT) * np.float32(1000.0))


def neighbours(r, c, h, w):
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        rr, cc = r + dr, c + dc
        if 0 <= rr < h and 0 <= cc < w:
            yield rr, cc


def remove_specks(cls):
    h, w = cls.shape
    seen = np.zeros_like(cls, dtype=bool)
    for r0 in range(h):
        for c0 in range(w):
            if seen[r0, c0] or cls[r0, c0] != OBJECT:
                continue
            stack, comp, tool = [(r0, c0)], [], False
            seen[r0, c0] = True
            while stack:
                r, c = stack.pop()
                comp.append((r, c))
                for rr, cc in neighbours(r, c, h, w):
                    tool |= cls[rr, cc] == TOOL
                    if not seen[rr, cc] and cls[rr, cc] == OBJECT:
                        seen[rr, cc] = True
                        stack.append((rr, cc))
            if len(comp) < SPECK and not tool:
                for r, c in comp:
                    cls[r, c] = BACKGROUND


def fill_holes(hgt, cls):
    before = cls.copy()
    h, w = cls.shape
    for r in range(h):
        for c in range(w):
            if before[r, c] != BACKGROUND:
                continue
            across = 0 < c < w - 1 and before[r, c - 1] == OBJECT and before[r, c + 1] == OBJECT
            along = 0 < r < h - 1 and before[r - 1, c] == OBJECT and before[r + 1, c] == OBJECT
            if not (across or along):
                continue
            cls[r, c] = OBJECT
            if hgt[r, c] == 0:
                a, b = ((r, c - 1), (r, c + 1)) if across else ((r - 1, c), (r + 1, c))
                hgt[r, c] = (int(hgt[a]) + int(hgt[b])) // 2


def boundary_from_heights(hgt, cls):
    floor, similar = units(MIN_OBJECT_MM), units(SIMILAR_MM)
    h, w = cls.shape
    before = cls.copy()
    for r in range(h):
        for c in range(w):
            if before[r, c] == OBJECT and np.float32(hgt[r, c]) < floor and any(
                before[p] == BACKGROUND for p in neighbours(r, c, h, w)
            ):
                cls[r, c] = BACKGROUND
    trimmed = cls.copy()
    for r in range(WALL_BORDER, h - WALL_BORDER):
        for c in range(WALL_BORDER, w - WALL_BORDER):
            if trimmed[r, c] != BACKGROUND or np.float32(hgt[r, c]) < floor:
                continue
            if any(
                trimmed[p] == OBJECT and abs(np.float32(hgt[r, c]) - np.float32(hgt[p])) <= similar
                for p in neighbours(r, c, h, w)
            ):
                cls[r, c] = OBJECT


def clean(image):
    """A cleaned copy of one uint8 [2, H, W] image (height, class mask)."""
    out = np.array(image, dtype=np.uint8, copy=True)
    hgt, cls = out[0], out[1]
    remove_specks(cls)
    fill_holes(hgt, cls)
    boundary_from_heights(hgt, cls)
    return out


if __name__ == "__main__":
    from safetensors.numpy import load_file, save_file

    stack = load_file(sys.argv[1])["images"]
    save_file({"images": np.stack([clean(img) for img in stack])}, sys.argv[2])
