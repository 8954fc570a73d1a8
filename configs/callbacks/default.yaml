# The CallbacksConfig defaults: one checkpoint at the end (last.ckpt; every checkpoint kept), the LR
# monitor, and no closed-loop sim evaluation during training (callbacks.sim_eval.enabled=true
# evaluates checkpoint files in background processes: affordvla.training.sim_eval). Its evaluator
# takes extra arguments ('callbacks.sim_eval.overrides=["videos=0"]') and environment
# (+callbacks.sim_eval.env.CUDA_VISIBLE_DEVICES=1).
