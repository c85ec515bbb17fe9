"""The apps wing: the ehs-rt commands, studies and benchmarks, above every core package."""
