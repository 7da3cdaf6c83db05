# Grid cell: barrier link_cbf, perception fixed_camera.
defaults: base.yaml
env:
  perception: fixed_camera
  barrier: link_cbf
