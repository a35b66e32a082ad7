"""``python -m sgpo_diff.bench {safeguard,envs,train,all}``."""

from sgpo_diff.bench import main

main()
