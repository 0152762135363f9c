# The largest --buffer-size the memory check accepts for the paper preset on this GPU, trained for
# three chunks with a checkpoint offered after each (writes overlap chunks): it must not run out.
set -u
L=$(python3 -c "
import dataclasses
from arbjax.errors import UsageError
from arbjax.run import memory
from arbjax.run.program import PRESETS
c = PRESETS['paper']
lo, hi = 50_000, 50_000_000
while hi - lo > 1000:
    mid = (lo + hi) // 2
    try:
        memory.check_training(dataclasses.replace(c, ddpg=dataclasses.replace(c.ddpg, buffer_size=mid))); lo = mid
    except UsageError:
        hi = mid
print(lo)")
echo "largest accepted buffer $L"
python3 -m arbjax.train --preset paper --buffer-size $((L + 2000)) --run /tmp/refused 2>&1 | tail -1
/usr/bin/time -f "wall %e s maxrss %M kB" timeout 280 python3 -m arbjax.train --preset paper --buffer-size $L --episodes 60 --checkpoint-interval 0 --no-eval --run /tmp/near 2>&1 | tr '\r' '\n' | grep -v "agents:" | tail -8; echo "rc=${PIPESTATUS[0]}"
ls /tmp/near/checkpoints
