"""One module per pipeline stage (`wmdagger_jax.stages.<name>`), each registering itself with
`@pipeline.stage`. A stage module is a short adapter: it reads its inputs from the run directory
(rundir.RunDir), calls the library (sim, training, aggregation, methods, report, ...) and writes its
outputs into `ctx.out_dir`. Nothing outside this package imports a stage (tests/test_imports.py)."""
