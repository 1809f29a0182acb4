set -u
for fov in 120 75; do
  start=$(date +%s)
  python -m wmdagger_jax.train --config configs/push.py:tiny --workdir /tmp/fov/run$fov \
    --config.sim.fovy_deg=$fov --config.eval.methods=bc,oracle_wm --config.eval.num_episodes=256 \
    --config.synthesis.num_samples=256 --config.run.progress=False --config.eval.num_videos=0 > /tmp/fov/run$fov.log 2>&1
  echo "fov $fov rc=$? $(( $(date +%s) - start )) s" >> /tmp/fov/screen.txt
done
