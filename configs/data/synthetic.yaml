# Generated, seeded table-top scenes: a target named by the instruction among distractors,
# GT + external masks, states, and expert action chunks that depend on the target's position.
name: synthetic
