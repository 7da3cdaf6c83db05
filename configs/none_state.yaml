# Grid cell: no barrier shaping, state-oracle perception.
defaults: base.yaml
env:
  perception: state
  barrier: none
