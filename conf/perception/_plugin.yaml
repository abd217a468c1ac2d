# Any installed perception plugin without a YAML of its own (the CLI maps perception=NAME here).
name: ???
params: {}
