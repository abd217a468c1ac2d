# Any installed robot plugin without a YAML of its own (the CLI maps robot=NAME here).
name: ???
params: {}
