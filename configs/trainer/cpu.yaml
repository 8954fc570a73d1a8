# One CPU process in fp32: the TrainerConfig defaults (200 steps, logging every 5, gradient clip 1.0).
