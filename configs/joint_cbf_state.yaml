# Grid cell: barrier joint_cbf, perception state.
defaults: base.yaml
env:
  perception: state
  barrier: joint_cbf
