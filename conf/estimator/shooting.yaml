# A warm-started clamped-clamped solve on the model every cycle, best fit among candidate equilibria.
name: shooting
params: {}
