"""``python -m sgpo_diff.bench {safeguard,envs,train,safety_gymnasium,all}``."""

from sgpo_diff.bench import main

main()
