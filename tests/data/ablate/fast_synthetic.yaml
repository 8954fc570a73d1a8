# Test preset (tests/test_ablate.py): every row trains 2 steps on the generated synthetic scenes at
# the tests' scale (64 px, 16 samples), no sim evaluation, so a whole table takes seconds per row.
description: test preset, 2 synthetic steps per row, no sim
fit:
  - data=synthetic
  - data.num_train_samples=16
  - data.num_val_samples=4
  - data.batch_size=2
  - data.val_batch_size=2
  - data.image_size=64
  - backbone.image.resize_to=[64,64]
  - pooling.k=4
  - trainer.max_steps=2
  - trainer.val_check_interval=2
  - trainer.limit_val_batches=1
  - trainer.enable_progress_bar=false
  - trainer.log_every_n_steps=1
  - logger=csv
sim: null
fit_timeout_s: 300
