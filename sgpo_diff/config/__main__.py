"""``python -m sgpo_diff.config --markdown``: the tables of config keys, by section."""

import sys

from sgpo_diff.config.keys import keys_table

if sys.argv[1:] != ["--markdown"]:
    sys.exit("usage: python -m sgpo_diff.config --markdown   (the tables of config keys)")
print(keys_table())
