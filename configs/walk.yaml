# The walk policy of the deployment regime: velocity-command tracking on flat ground,
# proprioception only (the same 384-input layout, with a non-zero command), no balls.
defaults: base.yaml
env:
  task: walk
  perception: none
  barrier: none
  throws:
    standing_fraction: 1.0
train:
  amp: false
