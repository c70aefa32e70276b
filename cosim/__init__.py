"""robofmu.cosim: stage 3 of the pipeline, the co-simulation master, scenarios, figures and the CLI."""
