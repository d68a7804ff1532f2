"""Regenerate models/face/data/mediapipe_on_ict.npz (MediaPipe's 478 landmarks on the ICT head)."""
import argparse
import json

from models.face import registration

if __name__ == "__main__":
    argparse.ArgumentParser(description=__doc__).parse_args()
    res = registration.register_topology()
    registration.save(res)
    print(json.dumps(res["stats"], indent=1))
    print(f"wrote {registration.OUT}")
