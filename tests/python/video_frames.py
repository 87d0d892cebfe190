"""Decodes a video with imageio and checks it: the frame count, the frame
size, and that the picture moves. Prints what it found."""
import sys

import imageio.v3 as iio
import numpy as np

path, frames_wanted, width, height = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
frames = iio.imread(path, index=None)
if frames.ndim != 4 or frames.shape[0] != frames_wanted:
    sys.exit(f"{path}: {frames.shape} frames, wanted {frames_wanted}")
if frames.shape[1:3] != (height, width):
    sys.exit(f"{path}: frames of {frames.shape[2]}x{frames.shape[1]}, wanted {width}x{height}")
rgb = frames[..., :3].astype(np.float64)
change = max(np.abs(rgb[i] - rgb[0]).mean() for i in range(1, len(rgb)))
if change < 0.5:
    sys.exit(f"{path}: the picture does not move (largest mean change from the first frame {change:.3f})")
print(f"{frames.shape[0]} frames of {width}x{height}, largest mean change from the first frame {change:.2f}")
