# resume=never: start fresh (ckpt_path=PATH still resumes from that checkpoint)
mode: never
