# The accelerator memory check (arbjax/run/memory.py) on a real GPU: what it reads, where it refuses,
# and whether a buffer it accepts near its limit really fits.
set -u
python3 - <<'PY'
import dataclasses, jax
from arbjax.errors import UsageError
from arbjax.run import memory
from arbjax.run.program import PRESETS
print("devices", jax.devices())
print("memory_stats", {k: v for k, v in jax.local_devices()[0].memory_stats().items() if "limit" in k or "total" in k})
have, whose = memory.device_bytes()
print("device_bytes", have, have / 2**30 if have else None, whose)
cfg = PRESETS["paper"]
memory.check_training(cfg); print("paper preset: accepted")
agents = cfg.seeds * len(cfg.variants)
limit = int(0.8 * have / (agents * memory.REPLAY_BYTES_PER_TRANSITION))
print("agents", agents, "largest accepted buffer", limit)
for size in (limit - 1000, limit + 1000):
    try:
        memory.check_training(dataclasses.replace(cfg, ddpg=dataclasses.replace(cfg.ddpg, buffer_size=size)))
        print(size, "accepted")
    except UsageError as e:
        print(size, "refused:", e)
PY
echo "--- CLI refusal"
/usr/bin/time -f "wall %e s" python3 -m arbjax.train --preset paper --buffer-size 100000000 --run /tmp/refused; echo "rc=$?"
echo "--- near the limit: set-up and one chunk"
L=$(python3 -c "
import jax; from arbjax.run import memory; from arbjax.run.program import PRESETS
c = PRESETS['paper']; have, _ = memory.device_bytes(); print(int(0.8 * have / (c.seeds * len(c.variants) * memory.REPLAY_BYTES_PER_TRANSITION)) - 1000)")
echo "buffer $L"
/usr/bin/time -f "wall %e s" timeout 200 python3 -m arbjax.train --preset paper --buffer-size $L --episodes 20 --no-eval --run /tmp/near 2>&1 | tail -8; echo "rc=${PIPESTATUS[0]}"
nvidia-smi --query-gpu=name,memory.total,memory.used --format=csv
