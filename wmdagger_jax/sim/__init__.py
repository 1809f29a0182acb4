"""MJX simulation: scenes, the env contract (`env`), the JAX renderer (`render`), tasks with scripted
experts (`tasks`: the registry imports neither JAX nor MuJoCo), expert/play controllers (`expert`,
`play`), the one closed-loop rollout (`rollout`) and closed-loop evaluation (`evaluate`).

CPU: jitted MJX rollouts deadlock in XLA:CPU's thread pool at 16+ envs per call on a 2-core machine
(jax 0.10.2); `expert.safe_batch` caps every MJX batch at 8 envs on the CPU backend, which is what
avoids it. The entry points also set `--xla_cpu_multi_thread_eigen=false` before JAX starts
(`parallel.configure_xla`), kept as a belt for the Eigen pool (BENCHMARKS.md: its measured cost).
"""
