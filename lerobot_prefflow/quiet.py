"""Keep the video encoders' banners off the console.

LeRobot encodes episode videos with SVT-AV1 through PyAV. SVT-AV1 prints a dozen `Svt[info]` lines per video to
stderr unless `SVT_LOG` asks for less, and LeRobot's encoder thread hands FFmpeg its own log callback back after
each video (`av.logging.restore_default_callback()`), so the mp4 muxer's `Starting second pass: moving the moov
atom` reaches the terminal at FFmpeg's default level. Errors still print. Set `SVT_LOG=3` to see the banners.
"""

from __future__ import annotations

import os


def quiet_video_encoders() -> None:
    """Errors only from SVT-AV1 and FFmpeg's own logger, in this process (call before the first video)."""
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 reads it when an encoder starts: 1 = errors
    try:
        import av.logging
    except ImportError:  # no PyAV: no videos either
        return
    av.logging.set_libav_level(av.logging.ERROR)
