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
        stream = {k: rr.RecordingStream(setup["application_id"], recording_id=setup["recording_id"])
                  for k in ("save", "stdout", "url") if sinks.get(k)}
        if "save" in stream:
            stream["save"].save(sinks["save"], default_blueprint=blueprint)
        if "stdout" in stream:
            stream["stdout"].stdout(default_blueprint=blueprint)
        self.files = [rec for k, rec in stream.items() if k != "url"]
        self.viewer = self.connecting = None
        if "url" in stream:
            # rerun's connect returns only after up to 5 s when nobody answers: connect aside, meanwhile
            # the stream keeps what is logged and hands it over once connected
            self.viewer = stream["url"]
            self.connecting = threading.Thread(target=self.viewer.connect_grpc, args=(sinks["url"],),
                                               kwargs={"default_blueprint": blueprint}, daemon=True)
            self.connecting.start()
        self.rec = scene.Streams(list(stream.values()))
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
        if self.viewer is not None:
            self.connecting.join(deliver_s)
            try:
                ok = not self.connecting.is_alive()
                self.viewer.flush(timeout_sec=deliver_s if ok else 0.0)
            except RuntimeError:
                ok = False
        if not ok and warn:
            print(f"rerun: no viewer took the recording at {self.setup['sinks']['url']} (is one running? start it "
                  "with `rerun`, or record with --save FILE); the run itself is not affected",
                  file=sys.stderr, flush=True)
        return ok
