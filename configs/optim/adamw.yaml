# The paper's AdamW: the OptimConfig defaults (LR VLM 1e-5, action head 1e-4, rest 2.5e-5, cosine to
# 1e-6 after a 5% warmup per stage, betas [0.9, 0.95], weight decay 1e-8).
