"""One module per pipeline stage (`wmdagger_jax.stages.<name>`), each registering itself with
`@pipeline.stage`. A stage module is thin: it reads its inputs from the workdir, calls the library
code of its package (sim, data, models, aggregation, ...) and writes its outputs into `ctx.out_dir`."""
