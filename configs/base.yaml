# Shared settings of every run. Defaults not listed here are the dataclass defaults in
# src/pacman_rl/config.py (the paper's values); each field there documents itself.
device: auto          # auto | cuda | cpu
seed: 0
sim:
  timestep: 0.005     # s; 4 substeps -> 50 Hz control
  substeps: 4
  solver_iterations: 10
  ls_iterations: 20
  nconmax: 48         # contacts per world
  njmax: 192          # constraint rows per world
env:
  num_envs: 8192
  episode_length_s: 20.0
  perception: state   # state | fixed_camera | gimbal
  barrier: none       # none | link_cbf | joint_cbf | joint_cbf_filter (eval only)
  throws:
    distribution: frontal
    standing_fraction: 0.2
    up_fraction: 0.5
