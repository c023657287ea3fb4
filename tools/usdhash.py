"""The first 16 hex digits of a SHA-256 over every point-based prim's `points` time
samples of a USD file (its path, the time and the float32 bytes, in stage order): two
runs' USD hash the same exactly when their positions are bit-identical.

    .venv/bin/python tools/usdhash.py run.usdc
"""

import hashlib
import sys

from pxr import Usd, UsdGeom


def points_hash(path: str) -> str:
    stage = Usd.Stage.Open(path)
    h = hashlib.sha256()
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.PointBased):
            attr = UsdGeom.PointBased(prim).GetPointsAttr()
            for t in attr.GetTimeSamples():
                h.update(str(prim.GetPath()).encode())
                h.update(repr(t).encode())
                h.update(bytes(memoryview(attr.Get(t))))
    return h.hexdigest()[:16]


if __name__ == "__main__":
    print(points_hash(sys.argv[1]))
