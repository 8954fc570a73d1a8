# Generated, seeded table-top scenes: a target named by the instruction among distractors,
# GT + external masks, states, and expert action chunks that depend on the target's position.
name: synthetic
views: [primary, wrist]
image_size: 128
num_train_samples: 512
num_val_samples: 64
num_objects: 3
batch_size: 8
