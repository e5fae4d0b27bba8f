"""Records without the machine's paths (:mod:`tailorme.core.portable`)."""

from tailorme.core.portable import bare_path, portable, sanitise


def test_machine_paths_keep_their_last_part_and_nothing_else_changes():
    assert bare_path("/tmp/s/pop-f") == "pop-f" and bare_path("~/runs/a.json") == "a.json"
    assert bare_path("../x/y") == "y" and bare_path("pop-f") == "pop-f"
    assert bare_path("run/best.safetensors") == "run/best.safetensors"  # relative: kept
    assert sanitise(["tailorme", "--out=/a/b", "--model", "female:b0=/r/best.safetensors"]) \
        == "tailorme --out=b --model female:b0=best.safetensors"
    doc = {"command": ["train", "--population", "/tmp/p", "--lr", "1e-4"],
           "config": {"cache_dir": "/root/.cache/x", "epochs": 4, "note": None},
           "png": "/w/ship/female-skin-error.png", "date": "2026-12-22T01:22:57+00:00",
           "text": "3.2 mm/s at /tmp/q, sd 0.5", "/key": [1.5, True]}
    out = portable(doc)
    assert out == {"command": ["train", "--population", "p", "--lr", "1e-4"],
                   "config": {"cache_dir": "x", "epochs": 4, "note": None},
                   "png": "female-skin-error.png", "date": "2026-12-22T01:22:57+00:00",
                   "text": "3.2 mm/s at q, sd 0.5", "/key": [1.5, True]}
    assert portable(out) == out  # idempotent
