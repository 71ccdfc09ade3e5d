"""The recorder child's rerun side: open the recording's sinks, send rows, deliver at the end.

A file and a viewer are separate recording streams (same application and recording id), so
that a viewer nobody answers on can neither hold up the file nor cost it its footer.
"""

from __future__ import annotations

import sys
import threading

import rerun as rr

from . import scene


class Out:
    def __init__(self, setup: dict):
        self.setup = setup
        sinks = setup["sinks"]
        blueprint = scene.blueprint()
        self.files, self.viewers = [], []

        def stream():
            return rr.RecordingStream(setup["application_id"], recording_id=setup["recording_id"])

        if sinks.get("save"):
            rec = stream()
            rec.save(sinks["save"], default_blueprint=blueprint)
            self.files.append(rec)
        if sinks.get("stdout"):
            rec = stream()
            rec.stdout(default_blueprint=blueprint)
            self.files.append(rec)
        self.connecting = []
        if sinks.get("url"):
            # rerun's connect returns only after up to 5 s when nobody answers: connect aside, meanwhile
            # the stream keeps what is logged and hands it over once connected
            rec = stream()
            thread = threading.Thread(target=rec.connect_grpc, args=(sinks["url"],),
                                      kwargs={"default_blueprint": blueprint}, daemon=True)
            thread.start()
            self.connecting.append(thread)
            self.viewers.append(rec)
        self.rec = scene.Streams(self.files + self.viewers)
        kind = scene.PlantScene if setup["kind"] == "plant" else scene.ControllerScene
        self.scene = kind(self.rec, setup)
        self.scene.static()

    def send(self, rows, dropped: int = 0) -> None:
        self.setup["dropped"] = dropped
        self.scene.send(rows)

    def finish(self, deliver_s: float, warn: bool = True) -> bool:
        """Write the files out; give viewers deliver_s to take the rest. True if all got everything."""
        for rec in self.files:
            rec.flush()
            rec.disconnect()  # writes the footer
        ok = True
        for rec, thread in zip(self.viewers, self.connecting):
            thread.join(deliver_s)
            try:
                ok = ok and not thread.is_alive()
                rec.flush(timeout_sec=deliver_s if ok else 0.0)
            except RuntimeError:
                ok = False
        if not ok and warn:
            print(f"rerun: no viewer took the recording at {self.setup['sinks']['url']} (is one running? start it "
                  "with `rerun`, or record with --save FILE); the run itself is not affected",
                  file=sys.stderr, flush=True)
        return ok


def open(setup: dict) -> Out:  # noqa: A001 - the child calls sink.open(setup)
    return Out(setup)
