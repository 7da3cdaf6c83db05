# Sourced by the lent-GPU scripts (gpu_job.sh, gpu_mps_bench.sh): what every call on the GPU machine
# sets up. Warp's kernel cache in /tmp, which a warm machine keeps between calls (only its first call
# compiles), and CUDA MPS where the image has it, so that several training processes' small kernels
# share the GPU (a daemon already running is reused).
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warp-cache}
py=${PYTHON:-python3}
echo "warp kernel cache: $WARP_CACHE_PATH ($(find "$WARP_CACHE_PATH" -type f 2>/dev/null | wc -l) files)"
if command -v nvidia-cuda-mps-control >/dev/null 2>&1; then
  nvidia-cuda-mps-control -d 2>/dev/null  # fails harmlessly where a daemon already runs
  if pgrep -f nvidia-cuda-mps-control >/dev/null && $py -c "import torch; torch.zeros(1, device='cuda')" 2>/dev/null; then
    echo "CUDA MPS on"
  else
    echo quit | nvidia-cuda-mps-control 2>/dev/null; echo "CUDA MPS unavailable: runs take turns on the GPU"
  fi
fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | sed 's/^/GPU: /'
