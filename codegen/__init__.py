"""robofmu.codegen: stage 1 of the pipeline, the symbolic model (robot, controllers) as CasADi Functions."""
