#!/usr/bin/env bash
# Installs what a fresh machine (Debian 12, root, registries reachable) lacks
# to build, run and test the project. Idempotent: a second run does nothing.
set -euo pipefail

debian_packages=(
    libmujoco-dev       # MuJoCo 2.2.2 headers and libmujoco.so (FFI in sim/)
    libmujoco-samples   # mujoco-testspeed, the baseline of `actor bench`
    libdnnl-dev         # oneDNN 2.6 (libdnnl.so.2): the bf16/AMX backend of nn (loaded at run time; faer without it)
    mesa-vulkan-drivers # lavapipe: software Vulkan for the wgpu renderer
    libvulkan1          # the Vulkan loader
    libegl1             # EGL loader for wgpu's GL backend
    libegl-mesa0        # Mesa EGL (llvmpipe: the renderer's default without a GPU)
    libgl1-mesa-dri     # llvmpipe itself
    python3-venv        # the PyTorch reference benchmark's virtual environment
    python3-pip         # pip, where python3 is Debian's own
    procps              # pgrep: launch/soak.sh finds the run's processes
    passwd              # useradd/userdel: launch/other-user-test.sh's second user
    util-linux          # runuser (other-user-test.sh acts as that user), unshare (two-hosts-test.sh's mount namespaces)
    mount               # mount: two-hosts-test.sh's private /dev/shm and /tmp/iceoryx2
)
python_packages=(
    mcap                  # official MCAP reader: demos are checked against it
    mcap-protobuf-support # decodes the foxglove.RawImage frames
    protobuf
    safetensors           # checkpoints and parameter files read back from Python
    numpy
    matplotlib            # the PNGs of launch/experiment.sh and launch/learning-curves.sh
)

missing=()
for p in "${debian_packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    echo "setup: installing Debian packages: ${missing[*]}" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq "${missing[@]}" >/dev/null
fi

if ! python3 -c "import mcap, mcap_protobuf, google.protobuf, safetensors, numpy, matplotlib" 2>/dev/null; then
    echo "setup: installing Python packages: ${python_packages[*]}" >&2
    # A Debian-managed python3 refuses plain installs (PEP 668); retry there
    # with the flag that allows them.
    python3 -m pip install -q "${python_packages[@]}" ||
        python3 -m pip install -q --break-system-packages "${python_packages[@]}"
fi

if ! command -v cargo >/dev/null; then
    echo "setup: cargo not found; install the Rust toolchain (rustup) first" >&2
    exit 1
fi
