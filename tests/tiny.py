"""The tests' smallest training run, `TINY`: the flags of `python -m arbjax.train` that make it
(the cpu preset otherwise). Two chunks, the first holding the end of the warm-up (episode 1) and
ending with the actor's delay (episode 2), so that a resume starts where both learn. The README's
first example trains the same config, so that its test shares TINY's compiled programs."""

TINY = ["--episodes", "4", "--chunk", "2", "--warmup-episodes", "1", "--actor-delay-episodes", "1",
        "--seeds", "1", "--pretrain-episodes", "2", "--pretrain-steps", "20", "--batch-size", "16",
        "--buffer-size", "500", "--no-eval"]
