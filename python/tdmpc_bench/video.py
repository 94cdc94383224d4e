"""Evaluation videos: RGB frames from the Rust side streamed into an H.264 mp4 by the ffmpeg
that the imageio-ffmpeg wheel ships (no system ffmpeg needed)."""

import imageio_ffmpeg


class Writer:
    """An mp4 at `path`, `width` x `height` pixels, `fps` frames a second; frames arrive as
    bytes of height x width x 3 (RGB, rows top to bottom)."""

    def __init__(self, path, width, height, fps):
        self._frames = imageio_ffmpeg.write_frames(
            path, (width, height), fps=fps, codec="libx264", pix_fmt_out="yuv420p", macro_block_size=1,
            # ffmpeg names the container by the file's extension; the Rust side writes under a
            # temporary name, so say it.
            output_params=["-f", "mp4"],
        )
        self._frames.send(None)

    def append(self, rgb):
        self._frames.send(rgb)

    def close(self):
        self._frames.close()


def check():
    """Raise if the encoder cannot run (the ffmpeg binary the wheel ships is found here)."""
    imageio_ffmpeg.get_ffmpeg_exe()
