"""Text-query controls in nerfstudio's viewer (``ns-viewer``, and live during ``ns-train``).

The controls appear under "Custom Elements / model / query_controls": a text box for the query,
negative texts, a selection threshold, the neighbour expansion, and a status line. The outputs to
look at are picked in the viewer's usual output dropdown (see :mod:`oig_nerfstudio.model.eval_outputs`):
``selection`` (the object rendered alone), ``relevancy``, ``selection_overlay`` (the selection over
the RGB render), ``coarse_clusters`` / ``fine_clusters`` and ``instance_features``. Before the
codebook and the language binding exist, the status line says so and the outputs stay plain.

When the controls are installed into the viewer they print the address to open
(:func:`viewer_address`): viser's own banner shows only the address it listens on, ``0.0.0.0`` by
default, which is not one a browser can open.
"""

from __future__ import annotations

import socket
from typing import Optional

import torch
from nerfstudio.utils.rich_utils import CONSOLE

from oig_nerfstudio.query.field import QueryError
from oig_nerfstudio.query.session import QuerySession


ALL_INTERFACES = ("0.0.0.0", "::", "")
"""Hosts that mean "listen on every interface" (no browser opens them)."""


def viewer_address(host: str, port: int) -> str:
    """The line saying where to open the viewer: its local URL, and how to reach it from elsewhere."""
    if host in ALL_INTERFACES:
        return (f"Open the viewer (text queries under Custom Elements) at http://127.0.0.1:{port} on this machine; "
                f"it listens on all interfaces, so from another one at http://{socket.gethostname()}:{port} "
                f"(or through an SSH tunnel: ssh -L {port}:127.0.0.1:{port} <this machine>)")
    return f"Open the viewer (text queries under Custom Elements) at http://{host}:{port}"


def _announcing(text_class):
    """A ViewerText that prints :func:`viewer_address` once it is installed into the viewer's server."""

    class AnnouncingText(text_class):
        def install(self, viser_server) -> None:
            super().install(viser_server)
            CONSOLE.print(viewer_address(str(viser_server.get_host()), int(viser_server.get_port())),
                          markup=False, highlight=False, soft_wrap=True)

    return AnnouncingText


class QueryControls(torch.nn.Module):
    """Viewer elements wired to a :class:`~oig_nerfstudio.query.session.QuerySession` (no parameters)."""

    def __init__(self, model):
        super().__init__()
        from nerfstudio.viewer.viewer_elements import ViewerCheckbox, ViewerSlider, ViewerText

        self.__dict__["_model"] = model  # not a submodule (the model owns these controls)
        self.__dict__["_session"] = None
        self.__dict__["_text_source"] = {}
        self.query = _announcing(ViewerText)("Query", "", cb_hook=self._update,
                                             hint="Text to look for, e.g. 'the teapot'")
        self.negatives = ViewerText("Negative texts", "", cb_hook=self._update,
                                    hint="Comma-separated texts the selection should not be")
        self.threshold = ViewerSlider("Selection threshold", 1.0, 0.0, 1.0, 0.01, cb_hook=self._update,
                                      hint="1 = the best leaf (and its neighbours); lower adds leaves by relevancy")
        self.neighbours = ViewerCheckbox("Neighbour leaves", True, cb_hook=self._update,
                                         hint="Also select close leaves among the top 10")
        self.status = ViewerText("Query status", "type a text query", disabled=True)

    def set_text_source(self, data_dir=None, preprocess=None) -> None:
        """Where the text encoder comes from: the scene's data folder (a ``text_embeddings.json``) and the
        preprocessing config that made the image features (set by the pipeline)."""
        self.__dict__["_text_source"] = {"data_dir": data_dir, "preprocess": preprocess}
        self.__dict__["_session"] = None

    def _set_status(self, text: str) -> None:
        self.status.value = text

    def _update(self, _element=None) -> None:
        model = self.__dict__["_model"]
        text = (self.query.value or "").strip()
        if not text:
            model.query_state = None
            self._set_status("type a text query")
            return
        try:
            session = self.__dict__["_session"]
            if session is None:
                session = QuerySession.for_model(model, **self.__dict__["_text_source"])
                self.__dict__["_session"] = session
            problem = session.ready()
            if problem:
                model.query_state = None
                self._set_status(problem)
                return
            negatives = [t.strip() for t in (self.negatives.value or "").split(",") if t.strip()]
            res = session.set_query(text, negatives, neighbours=bool(self.neighbours.value),
                                    threshold=float(self.threshold.value))
            self._set_status(f"best leaf {res.best_leaf} (score {res.best_score:.3f}): "
                             f"{int(res.selected.sum())} Gaussians in {res.selected_leaves.numel()} leaves")
        except (QueryError, FileNotFoundError, ValueError) as err:
            model.query_state = None
            self._set_status(f"cannot answer: {err}")

    def apply(self, text: str, negatives: str = "", threshold: float = 1.0, neighbours: bool = True) -> Optional[str]:
        """Set the controls programmatically (tests, scripts) and run the query; returns the status."""
        self.query.value = text
        self.negatives.value = negatives
        self.threshold.value = threshold
        self.neighbours.value = neighbours
        self._update()
        return self.status.value
