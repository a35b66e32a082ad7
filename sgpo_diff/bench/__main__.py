"""``python -m sgpo_diff.bench {safeguard,envs,train,act,safety_gymnasium,profile,lanes,all,compare,compare-train,floor}``."""

import sys

from sgpo_diff.bench import main

sys.exit(main())
