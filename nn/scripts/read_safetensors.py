"""Prints `name shape sum` for every tensor of a safetensors file, one a line.

Used by nn's tests to show that parameter files written in Rust load in
Python's `safetensors` (needs `pip install safetensors numpy`).
"""

import sys

from safetensors.numpy import load_file

tensors = load_file(sys.argv[1])
for name in sorted(tensors):
    t = tensors[name]
    shape = "x".join(str(d) for d in t.shape)
    print(f"{name} {t.dtype} {shape} {float(t.astype('float64').sum()):.6f}")
