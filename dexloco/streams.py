"""Warp as this project uses it: quiet, and one wrapper per torch CUDA stream, so that Warp's
launches are ordered with torch's work (and captured with it in a CUDA graph)."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator, Sequence

import torch
import warp as wp

wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING  # no line per loaded kernel module
_warp_ready = False


def init_warp() -> None:
    """``wp.init()``, once; where torch sees no CUDA, without the line Warp's native code writes to
    stderr on finding no CUDA driver: the CPU is what is meant there, and that line would stand in
    every CPU run and before every one-line ``error:`` of our scripts."""
    global _warp_ready
    if _warp_ready:
        return
    with contextlib.nullcontext() if torch.cuda.is_available() else _native_stderr_discarded():
        wp.init()
    _warp_ready = True


@contextlib.contextmanager
def _native_stderr_discarded() -> Iterator[None]:
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)

# (device index, CUDA handle) -> Warp's wrapper. One per stream for the process: a wrapper that is
# garbage-collected unregisters its handle from Warp, even while a newer wrapper of the same
# handle is in use, and Warp's next capture on it fails with "unknown stream" (seen on an H200
# when a second sim was built after the first was dropped).
_WRAPPERS: dict[tuple[int, int], wp.Stream] = {}


def warp_stream(stream: torch.cuda.Stream) -> wp.Stream:
    """Warp's wrapper of a torch CUDA stream, made once and kept."""
    key = (stream.device_index, stream.cuda_stream)
    wrapper = _WRAPPERS.get(key)
    if wrapper is None:
        wrapper = _WRAPPERS[key] = wp.stream_from_torch(stream)
    return wrapper


def current_warp_stream(device: torch.device) -> wp.Stream | None:
    """The wrapper of torch's current stream on a CUDA ``device``; None on CPU."""
    return warp_stream(torch.cuda.current_stream(device)) if device.type == "cuda" else None


def warp_device(device: torch.device) -> str:
    """Warp's name of a torch device: "cpu" or "cuda:N"."""
    return "cpu" if device.type == "cpu" else f"cuda:{device.index if device.index is not None else 0}"


def warp_arrays(tensors: Sequence[torch.Tensor], device: torch.device) -> list[wp.array]:
    """Zero-copy Warp views of ``tensors`` moved to ``device``, for tables a kernel reads on every
    call: make them once and keep them (each view keeps its tensor alive)."""
    init_warp()  # the views need Warp's runtime
    return [wp.from_torch(t.to(device).contiguous()) for t in tensors]


def launch(kernel: wp.Kernel, dim: int | Sequence[int], device: torch.device, inputs: Sequence,
           outputs: Sequence) -> None:
    """``wp.launch`` on torch's current stream of ``device``: ordered with the torch work around it,
    and captured with it when the env step is recorded as a CUDA graph."""
    wp.launch(kernel, dim=dim, device=warp_device(device), stream=current_warp_stream(device),
              inputs=inputs, outputs=outputs)
