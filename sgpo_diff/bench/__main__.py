"""``python -m sgpo_diff.bench {safeguard,envs,train,safety_gymnasium,profile,all,compare}``."""

import sys

from sgpo_diff.bench import main

sys.exit(main())
