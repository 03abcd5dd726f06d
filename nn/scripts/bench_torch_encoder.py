"""PyTorch twin of examples/bench_conv.rs's encoder timing (CPU, N threads).

    python nn/scripts/bench_torch_encoder.py [batch] [image] [repeats]
"""

import json
import sys
import time

import torch
import torch.nn as tnn

batch = int(sys.argv[1]) if len(sys.argv) > 1 else 64
image = int(sys.argv[2]) if len(sys.argv) > 2 else 64
repeats = int(sys.argv[3]) if len(sys.argv) > 3 else 5


class Residual(tnn.Module):
    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, x):
        return x + self.inner(x)


def encoder(channels, convs_per_block, image, features):
    layers, in_ch, side = [], 3, image
    for ch in channels:
        layers += [tnn.Conv2d(in_ch, ch, 3, 2, 1), tnn.InstanceNorm2d(ch, affine=True), tnn.ELU()]
        inner = []
        for _ in range(1, convs_per_block):
            inner += [tnn.Conv2d(ch, ch, 3, 1, 1), tnn.InstanceNorm2d(ch, affine=True), tnn.ELU()]
        layers.append(Residual(tnn.Sequential(*inner)))
        in_ch, side = ch, side // 2
    layers += [tnn.Flatten(), tnn.Linear(in_ch * side * side, features), tnn.LayerNorm(features)]
    return tnn.Sequential(*layers)


def time_ms(f):
    """Mean ms per call: thread CPU time with one thread (robust to a loaded
    machine, like examples/bench_conv.rs), wall time otherwise."""
    f()
    clock = time.thread_time if torch.get_num_threads() == 1 else time.perf_counter
    start = clock()
    for _ in range(repeats):
        f()
    return (clock() - start) * 1e3 / repeats


x = torch.rand(batch, 3, image, image) * 2 - 1
for threads in (1, 2):
    torch.set_num_threads(threads)
    net = encoder([16, 32, 32], 3, image, 256)
    with torch.no_grad():
        fwd = time_ms(lambda: net(x))
    g = torch.full((batch, 256), 0.01)

    def fb():
        net.zero_grad(set_to_none=False)
        net(x).backward(g)

    print(json.dumps({"what": "torch encoder 16/32/32 x3", "batch": batch, "image": image, "threads": threads,
                      "forward_ms": round(fwd, 2), "forward_backward_ms": round(time_ms(fb), 2)}))
