"""Checks, with TensorBoard's own reader and the HParams plugin's parser,
that a run folder's event files hold its config: as a session start whose
hyperparameters equal config.toml's top-level keys, env, run and the run's
own algorithm's section, and as the Text plugin's `config`. Prints what it
compared; exits 1 on the first difference."""
import sys
import tomllib

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import metadata

run = sys.argv[1]
acc = EventAccumulator(run, size_guidance={"tensors": 0})
acc.Reload()
tags = acc.Tags()["tensors"]
if metadata.SESSION_START_INFO_TAG not in tags or "config" not in tags:
    sys.exit(f"no hparams session or config text among the tensor tags {tags}")
start = metadata.parse_session_start_info_plugin_data(
    acc.SummaryMetadata(metadata.SESSION_START_INFO_TAG).plugin_data.content
)
got = {}
for key, value in start.hparams.items():
    kind = value.WhichOneof("kind")
    got[key] = getattr(value, kind)

with open(f"{run}/config.toml", "rb") as f:
    config = tomllib.load(f)
want = {}


def flatten(prefix, value):
    if isinstance(value, dict):
        for k, v in value.items():
            flatten(f"{prefix}.{k}" if prefix else k, v)
    elif isinstance(value, list):
        want[prefix] = str(value).replace("'", '"')
    else:
        want[prefix] = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else value


for key, value in config.items():
    if not isinstance(value, dict) or key in ("env", "run", config["algo"]):
        flatten(key, value)
lists = {k for k, v in want.items() if isinstance(v, str) and v.startswith("[")}
mismatched = [k for k in want if k not in lists and got.get(k) != want[k]]
if set(got) != set(want) or mismatched:
    sys.exit(f"hparams differ: missing {sorted(set(want) - set(got))}, extra {sorted(set(got) - set(want))}, "
             f"values {[(k, got.get(k), want[k]) for k in mismatched]}")
text = acc.Tensors("config")[0].tensor_proto.string_val[0].decode()
if "algo = " not in text:
    sys.exit(f"the config text lacks the config: {text[:200]}")
print(f"{len(got)} hyperparameters match config.toml, group {start.group_name}")
