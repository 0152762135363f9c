set -u
L=$(python3 -c "
import jax; from arbjax.run import memory; from arbjax.run.program import PRESETS
c = PRESETS['paper']; have, _ = memory.device_bytes(); print(int((0.8 * have - 2**30) / (c.seeds * len(c.variants) * memory.REPLAY_BYTES_PER_TRANSITION)))")
echo "buffer $L"
/usr/bin/time -f "wall %e s maxrss %M kB" timeout 300 python3 -m arbjax.train --preset paper --buffer-size $L --episodes 20 --no-eval --run /tmp/near 2>&1 | tail -12; echo "rc=${PIPESTATUS[0]}"
