"""Media output: offscreen MuJoCo rendering to MP4 and frame encoding."""

from dexmpc.media.video import (
    VideoRecorder,
    encode_jpeg,
    encode_png,
    ensure_headless_gl,
    sample_frames,
)

__all__ = [
    "VideoRecorder",
    "encode_jpeg",
    "encode_png",
    "ensure_headless_gl",
    "sample_frames",
]
