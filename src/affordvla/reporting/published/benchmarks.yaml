# The paper's published numbers (Afford-VLA, ../shared/paper): read by affordvla.reporting.tables.
# Values in %; best/second: column indices the paper marks; group: the paper's rule between groups.
benchmarks:
  libero:
    title: LIBERO
    label: tab:benchmark_results
    columns: [Spatial, Object, Goal, Long, Average]
    keys: [spatial, object, goal, long]
    aggregate: mean
    notes: ['Success rates (%), 50 trials per task, 10 tasks per suite in the paper''s protocol; Average = mean of the four
        suites.']
    rows:
    - method: Diffusion Policy
      values: [78.5, 87.5, 73.5, 64.8, 76.1]
    - method: OpenVLA
      values: [84.7, 88.4, 79.2, 53.7, 76.5]
    - method: π0
      values: [96.8, 98.8, 95.8, 85.2, 94.2]
      second: [0, 1, 2]
    - method: π0-FAST
      values: [96.4, 96.8, 88.6, 60.2, 85.5]
    - method: CoT-VLA
      values: [87.5, 91.6, 87.6, 69.0, 83.9]
    - method: OpenVLA-OFT
      values: [95.2, 94.2, 95.2, 93.2, 94.5]
      second: [3]
    - method: GR00T-N1
      values: [94.4, 97.6, 93.0, 90.6, 93.9]
    - method: GR00T-N1.5
      values: [96.5, 98.5, 91.0, 91.5, 94.4]
    - method: DepthVLA
      values: [96.4, 98.0, 95.8, 89.2, 94.9]
      second: [2, 4]
      group: 1
    - method: SpatialVLA
      values: [88.2, 89.9, 78.6, 55.5, 78.1]
      group: 1
    - method: 4D-VLA
      values: [88.9, 95.2, 90.9, 79.1, 88.6]
      group: 1
    - method: SP-VLA
      values: [84.4, 85.6, 75.4, 54.2, 74.9]
      group: 1
    - method: VLA-OS
      values: [87.0, 96.5, 92.7, 66.0, 85.6]
      group: 1
    - method: CoA-VLA
      values: [85.3, 93.1, 85.8, 55.0, 79.8]
      group: 1
    - method: Afford-VLA (paper)
      values: [97.8, 99.6, 97.6, 94.6, 97.4]
      best: [0, 1, 2, 3, 4]
      group: 1
      ours: true
  simpler:
    title: SimplerEnv (WidowX / Bridge)
    label: tab:benchmark_results
    columns: [Put Spoon, Put Carrot, Stack Block, Put Eggplant, Average]
    keys: [put_spoon, put_carrot, stack_block, put_eggplant]
    aggregate: mean
    notes: ['Put Spoon: put spoon on towel; Put Carrot: put carrot on plate; Stack Block: stack green block on yellow block;
        Put Eggplant: put eggplant in yellow basket. Average = mean of the four tasks.']
    rows:
    - method: RT-1-X
      values: [0.0, 4.2, 0.0, 0.0, 1.1]
    - method: Octo-Base
      values: [15.8, 12.5, 0.0, 41.7, 17.5]
    - method: OpenVLA-OFT
      values: [34.2, 30.0, 30.0, 72.5, 41.8]
    - method: RoboVLM
      values: [50.0, 37.5, 0.0, 83.3, 42.7]
    - method: Magma
      values: [37.5, 29.2, 20.8, 91.7, 44.8]
    - method: CogACT
      values: [71.7, 50.8, 15.0, 67.5, 51.3]
      second: [0]
    - method: SpatialVLA
      values: [20.8, 20.8, 25.0, 70.8, 34.4]
    - method: TraceVLA
      values: [12.5, 16.6, 16.6, 65.0, 27.7]
    - method: VideoVLA
      values: [75.0, 20.8, 45.8, 70.8, 53.1]
      best: [0, 2]
    - method: π0
      values: [29.2, 62.5, 29.2, 91.6, 53.1]
    - method: π0.5
      values: [49.3, 64.7, 44.7, 69.7, 57.1]
      second: [1, 2, 4]
    - method: Isaac-GR00T-N1.6-Bridge
      values: [64.5, 65.5, 5.5, 93.0, 57.1]
      best: [1]
      second: [4]
    - method: Afford-VLA (paper)
      values: [66.6, 54.2, 14.6, 96.8, 58.1]
      best: [3, 4]
      ours: true
  libero_plus:
    title: LIBERO-Plus (zero-shot)
    label: tab:main_results_plus
    columns: [Camera, Robot, Language, Light, Background, Noise, Layout, Total]
    keys: [camera, robot, language, light, background, noise, layout]
    aggregate: pooled
    notes: ['The model trained on LIBERO, evaluated without fine-tuning. Total is over all tasks, not the plain mean of the
        seven columns (Afford-VLA: mean 79.7, Total 78.1); ours pools the episodes of the categories present.']
    rows:
    - method: OpenVLA
      values: [0.8, 3.5, 23.0, 8.1, 34.8, 15.2, 28.5, 15.6]
    - method: OpenVLA-OFT
      values: [56.4, 31.9, 79.5, 88.7, 93.3, 75.8, 74.2, 69.6]
      second: [0, 6, 7]
    - method: OpenVLA-OFT_w
      values: [10.4, 38.7, 70.5, 76.8, 93.6, 49.9, 69.9, 55.8]
      second: [4]
    - method: OpenVLA-OFT_m
      values: [55.6, 21.7, 81.0, 92.7, 91.0, 78.6, 68.7, 67.9]
      second: [2, 3]
    - method: NORA
      values: [2.2, 37.0, 65.1, 45.7, 58.6, 12.8, 62.1, 39.0]
    - method: WorldVLA
      values: [0.1, 27.9, 41.6, 43.7, 17.1, 10.9, 38.0, 25.0]
    - method: UniVLA
      values: [1.8, 46.2, 69.6, 69.0, 81.0, 21.2, 31.9, 42.9]
      second: [1]
    - method: π0
      values: [13.8, 6.0, 58.8, 85.0, 81.4, 79.0, 68.9, 53.6]
      second: [5]
    - method: π0-Fast
      values: [65.1, 21.6, 61.0, 73.2, 73.2, 74.4, 68.8, 61.6]
      best: [0]
    - method: RIPT-VLA
      values: [55.2, 31.2, 77.6, 88.4, 91.6, 73.5, 74.2, 68.4]
      second: [6]
    - method: Afford-VLA (paper)
      values: [56.0, 56.8, 91.5, 96.8, 97.0, 80.9, 78.9, 78.1]
      best: [1, 2, 3, 4, 5, 6, 7]
      group: 1
      ours: true
average_exceptions:
- table: libero
  method: 4D-VLA
  mean_of_columns: 88.525
- table: simpler
  method: OpenVLA-OFT
  mean_of_columns: 41.675
