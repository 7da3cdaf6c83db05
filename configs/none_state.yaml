# Grid cell: barrier none, perception state.
defaults: base.yaml
env:
  perception: state
  barrier: none
