# GR00T-style DiT-B: 16 layers, width 768, 12 heads, output 1024, 32 future tokens (the
# ActionHeadConfig defaults).
