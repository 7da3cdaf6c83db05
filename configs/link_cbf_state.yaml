# Grid cell: barrier link_cbf, perception state.
defaults: base.yaml
env:
  perception: state
  barrier: link_cbf
