# Grid cell: barrier link_cbf, perception gimbal.
defaults: base.yaml
env:
  perception: gimbal
  barrier: link_cbf
