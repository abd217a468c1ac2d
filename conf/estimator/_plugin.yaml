# Any installed estimator plugin without a YAML of its own (the CLI maps estimator=NAME here).
name: ???
params: {}
