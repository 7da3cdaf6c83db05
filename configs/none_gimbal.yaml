# Grid cell: barrier none, perception gimbal.
defaults: base.yaml
env:
  perception: gimbal
  barrier: none
