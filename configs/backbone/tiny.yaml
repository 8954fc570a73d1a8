# Random-init Qwen3-VL small enough for CPU tests and the demo (~0.2M params).
preset: tiny
image:
  resize_to: [128, 128]
