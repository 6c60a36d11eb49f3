"""OpenCV side of the YUYV->RGB benchmark (run by benches/yuyv_to_rgb.rs as a subprocess).

usage: python opencv_yuyv.py INPUT.yuyv WIDTH HEIGHT ITERATIONS THREADS OUTPUT.rgb
Reads the packed YUYV frame the Rust side wrote, times cv2.cvtColor(COLOR_YUV2RGB_YUYV) into
a preallocated output, writes that output for the comparison, and prints one line:
`opencv median_ns=<n> min_ns=<n> threads=<n> version=<v>`.
"""

import sys
import time

import cv2
import numpy as np


def main() -> int:
    src_path, width, height, iterations, threads, out_path = sys.argv[1:7]
    width, height, iterations, threads = int(width), int(height), int(iterations), int(threads)
    cv2.setNumThreads(threads)
    data = np.fromfile(src_path, dtype=np.uint8)
    if data.size != width * height * 2:
        print(f"input holds {data.size} bytes, {width}x{height} YUYV needs {width * height * 2}", file=sys.stderr)
        return 2
    src = data.reshape(height, width, 2)
    dst = np.empty((height, width, 3), dtype=np.uint8)
    for _ in range(10):
        cv2.cvtColor(src, cv2.COLOR_YUV2RGB_YUYV, dst=dst)
    samples = []
    for _ in range(iterations):
        t0 = time.perf_counter_ns()
        cv2.cvtColor(src, cv2.COLOR_YUV2RGB_YUYV, dst=dst)
        samples.append(time.perf_counter_ns() - t0)
    samples.sort()
    dst.tofile(out_path)
    print(f"opencv median_ns={samples[len(samples) // 2]} min_ns={samples[0]} threads={cv2.getNumThreads()} version={cv2.__version__}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
