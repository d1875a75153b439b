"""Every packaged experiment's trial configs against a committed snapshot.

`pbomac experiment` resumes a run by skipping finished trials, and refuses a finished trial whose
config differs from the spec's (``execution._finished_conflict``). A change to a preset or to a
config default therefore changes the trials of every packaged spec that reads it, and their
finished runs (results/ and users' run folders) no longer resume. This test names those trials. If
the change is meant, pin the old values in the specs that must stay resumable, or regenerate the
snapshot with ``python tests/test_spec_snapshot.py`` and say in the commit which experiments changed.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

from pbomac.running import experiment as ex

REPO = Path(__file__).resolve().parents[1]
SPECS = REPO / "configs" / "experiments"
SNAPSHOT = Path(__file__).resolve().parent / "data" / "packaged_trial_configs.json"


def _digest(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


def trial_digests() -> dict[str, dict[str, str]]:
    """Spec name -> trial id -> digest of its config: the trials expanded without a selection
    (those that wait for one are not there) and the selection's validation trials."""
    out = {}
    for path in sorted(SPECS.glob("*.json")):
        trials = ex.expand_spec(path, data_fn=lambda env: f"/data/{env}", check_paths=False)
        trials += ex.expand_selection(path, data_fn=lambda env: f"/data/{env}", check_paths=False)
        out[path.stem] = {t["id"]: _digest(t["config"]) for t in trials}
    return out


def test_packaged_trial_configs_match_the_snapshot():
    want = json.loads(SNAPSHOT.read_text())
    have = trial_digests()
    changed = {
        name: sorted(i for i in set(have.get(name, {})) | set(trials) if have.get(name, {}).get(i) != trials.get(i))
        for name, trials in want.items()
    }
    changed = {name: ids for name, ids in changed.items() if ids}
    new = sorted(set(have) - set(want))
    assert not changed and not new, (
        f"trial configs changed: {changed}; specs without a snapshot: {new}. Finished runs of these trials "
        "will not resume (see this file's docstring)."
    )


if __name__ == "__main__":
    SNAPSHOT.parent.mkdir(parents=True, exist_ok=True)
    SNAPSHOT.write_text(json.dumps(trial_digests(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {SNAPSHOT}", file=sys.stderr)
