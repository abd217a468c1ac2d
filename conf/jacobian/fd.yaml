name: fd
params:
  scheme: forward
