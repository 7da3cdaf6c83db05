# The walk policy of the deployment regime: velocity-command tracking on flat ground,
# proprioception only (the same 384-input layout, with a non-zero command), no balls.
defaults: base.yaml
env:
  task: walk
  perception: none
  barrier: none
  reference_init: 0.0   # the dodge clips are not gaits: start from the default stand
  home:
    fraction: 0.0       # the walk env draws its own commands
  throws:
    standing_fraction: 1.0
  rewards:
    base_height: 1.0    # keeps the pelvis up while walking (the dodge recipe drops this row)
train:
  amp: false
