# Any installed jacobian plugin without a YAML of its own (the CLI maps jacobian=NAME here).
name: ???
params: {}
