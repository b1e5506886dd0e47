"""Track files of the GPSFM benchmark (`M`, `FN`), read as a ViewGraph and its Tracks.

Format (MATLAB v5, checked on all eleven files in shared/data/gpsfm_tracks):
- `M`: 2n x N pixel tracks, rows 2i and 2i+1 are x and y in image i, 0 where
  the point is not seen. None of the files uses NaN; NaN or Inf is rejected.
- `FN`: 3n x 3n measured fundamental matrices, block (i, j) at rows 3i..3i+2,
  columns 3j..3j+2, with x_i^T F_ij x_j = 0; all-zero blocks are unmeasured pairs.
- `pointMatchesInliers` (optional): its [i, j, 0] entry is the number of
  tracks seen in both i and j, which this reader recomputes from `M`.

The files carry no image sizes. Each image gets the bounding box of all
observations, rounded up to a multiple of 16 pixels (this recovers 512x512,
768x576 and 1936x1296 on Corridor, House and the Lund sets); `info` says
that the sizes are an estimate.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..tracks import Tracks
from ..viewgraph import ViewGraph


def _loadmat(path: str, conn) -> None:
    """In the child: read the file and send ("ok", variables) or ("error", message) back."""
    try:
        import scipy.io

        conn.send(("ok", {k: v for k, v in scipy.io.loadmat(path).items() if not k.startswith("__")}))
    except Exception as e:
        conn.send(("error", str(e)))
    finally:
        conn.close()


def _load(path: Path, reader=_loadmat) -> dict:
    """The file's variables, read by scipy in a child process.

    scipy's MATLAB reader can die with a segmentation fault on a damaged file
    (found by tests/fuzz); in a child, that costs the child, not the GUI or
    the run. A fork server keeps the per-file cost to milliseconds. A child
    that dies is reported as such, with how it ended: the file is the likely
    cause, but a child killed for memory, or one that could not start, dies
    the same way.
    """
    import multiprocessing
    import signal

    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    ctx = multiprocessing.get_context(method)
    if method == "forkserver":
        ctx.set_forkserver_preload(["scipy.io"])  # takes effect when the server starts, once per process
    receive, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=reader, args=(str(path), send), daemon=True)
    child.start()
    send.close()
    try:
        kind, payload = receive.recv()
    except EOFError:
        child.join()
        died = f"{path}: the worker process reading it died ({_ending(child.exitcode)}) before it finished"
        if child.exitcode is not None and -child.exitcode in (signal.SIGSEGV, signal.SIGBUS, signal.SIGABRT):
            raise InputError(died + "; scipy's MATLAB reader dies like this on a damaged file") from None
        raise RuntimeError(died) from None  # not the file's doing: a worker that could not start, or was killed
    finally:
        receive.close()
        child.join()
    if kind == "error":
        raise InputError(f"{path}: not a MATLAB track file that scipy can read ({payload})")
    return payload


def _ending(exitcode: int | None) -> str:
    """How a child process ended, in words: 'killed by SIGSEGV', 'exit code 1'."""
    import signal

    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


def _array(path: Path, data: dict, key: str) -> np.ndarray:
    if key not in data:
        found = ", ".join(k for k in data if not k.startswith("__")) or "nothing"
        raise InputError(f"{path}: no variable {key!r} (found {found})")
    a = data[key]
    if (not isinstance(a, np.ndarray) or a.ndim != 2 or not np.issubdtype(a.dtype, np.number)
            or np.issubdtype(a.dtype, np.complexfloating)):
        raise InputError(f"{path}: {key} must be a real numeric matrix")
    a = np.asarray(a, dtype=float)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{path}: {key} holds NaN or Inf ({int(np.count_nonzero(~np.isfinite(a)))} entries)")
    return a


def read_tracks_mat(path: str | Path) -> tuple[ViewGraph, Tracks]:
    """The uncalibrated ViewGraph (K=None, E=None) and the Tracks of a GPSFM track file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    data = _load(path)
    M = _array(path, data, "M")
    FN = _array(path, data, "FN")
    if M.shape[0] % 2 or M.shape[0] < 6:
        raise InputError(f"{path}: M must be 2n x N with n >= 3 images, got {M.shape[0]} x {M.shape[1]}")
    n = M.shape[0] // 2
    if FN.shape != (3 * n, 3 * n):
        raise InputError(f"{path}: FN must be {3 * n} x {3 * n} for the {n} images of M, got {FN.shape[0]} x {FN.shape[1]}")
    xy = M.reshape(n, 2, -1).transpose(0, 2, 1)  # (n, N, 2)
    seen = np.any(xy != 0, axis=2)  # (n, N)
    keep = seen.sum(axis=0) >= 2
    xy, seen = xy[:, keep], seen[:, keep]
    n_tracks = xy.shape[1]
    if n_tracks == 0:
        raise InputError(f"{path}: M holds no point seen in two images")

    kp_of = np.cumsum(seen, axis=1) - 1  # keypoint index of track t in image i, where seen
    keypoints = [xy[i][seen[i]] for i in range(n)]

    blocks = FN.reshape(n, 3, n, 3).transpose(0, 2, 1, 3)  # (n, n, 3, 3)
    measured = np.any(blocks != 0, axis=(2, 3))
    ii, jj = np.nonzero(np.triu(measured | measured.T, 1))
    F = blocks[ii, jj]
    # a pair given only below the diagonal: block (j, i) = F_ij^T
    lower_only = ~measured[ii, jj]
    F[lower_only] = np.swapaxes(blocks[jj[lower_only], ii[lower_only]], -1, -2)
    F = F / np.abs(F).max(axis=(1, 2), keepdims=True)  # first: the norm of tiny or huge blocks under/overflows
    F = F / np.linalg.norm(F, axis=(1, 2), keepdims=True)
    inliers = []
    for i, j in zip(ii, jj):
        t = np.flatnonzero(seen[i] & seen[j])
        inliers.append(np.stack([kp_of[i, t], kp_of[j, t]], axis=1))

    track, image = np.nonzero(seen.T)  # row-major: sorted by track, then image
    tracks = Tracks(track=track, image=image, keypoint=kp_of[image, track], xy=xy[image, track], n_tracks=n_tracks)

    extent = np.max(np.concatenate(keypoints), axis=0)
    size = np.maximum(16.0 * np.ceil((extent + 1.0) / 16.0), 16.0)  # at least 16: all coordinates may be negative
    graph = ViewGraph(
        names=[f"{path.stem}_{i:04d}" for i in range(n)],
        sizes=np.repeat(size[None], n, axis=0),
        keypoints=keypoints,
        pairs=np.stack([ii, jj], axis=1).astype(int).reshape(-1, 2),
        inliers=inliers,
        F=F.reshape(-1, 3, 3),
        info={"source": "tracks_mat", "path": str(path), "sizes_estimated": True,
              "n_tracks": n_tracks, "dropped_single_view_tracks": int(np.count_nonzero(~keep))},
    )
    return graph, tracks
