"""Test-only estimators, registered when the server imports this module
(CAS6D_ESTIMATOR_MODULES=tests.api.fake_estimators, CAS6D_ESTIMATOR=test-oracle).

`test-oracle` answers with the pose of the support view whose image equals the query image
(pixel-exact), so API plumbing (units, conventions, decoding) can be checked exactly without a
real estimator.  Other queries: the first support pose when the image has texture, not found
for a flat image.  Also for tests:

* a support set whose images are all flat is rejected (raises -> 422 at upload);
* `options.stages = n` sleeps n * 0.25 s in `estimate` (to fill the work queue);
* `options.prior_pose` is returned as the pose (tracking pass-through);
* a support set whose id starts with "slowbuild" sleeps 5 s while preparing (kill -9 test).

`test-kept` is `test-oracle` with a kept preparation (cross-replica tests).
"""

from __future__ import annotations

import hashlib
import json
import time

import numpy as np

from service.estimators import Candidate, Estimator, PoseEstimate, register


def _digest(image: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()


@register("test-oracle")
class OracleEstimator(Estimator):
    def __init__(self, support, options=None) -> None:
        super().__init__(support, options)
        if all(float(v.image.std()) < 1.0 for v in support.views):
            raise ValueError("every support image is flat; nothing to match")
        if support.id.startswith("slowbuild"):
            time.sleep(5.0)
        self.index = {_digest(v.image): i for i, v in enumerate(support.views)}

    def estimate(self, image: np.ndarray, K: np.ndarray) -> PoseEstimate:
        t0 = time.perf_counter()
        if self.options.stages:
            time.sleep(0.25 * self.options.stages)
        prior = self.options.prior_pose
        i = self.index.get(_digest(image))
        if prior is not None:
            pose = np.asarray(prior, float)
        elif i is not None:
            pose = self.support.views[i].pose
        elif float(image.std()) >= 1.0:
            i = 0
            pose = self.support.views[0].pose
        else:
            return PoseEstimate(None, 0.0, timing_ms={"oracle": 0.01})
        h, w = image.shape[:2]
        n = max(1, self.options.top_k)
        cands = [Candidate(self.support.views[j % len(self.support.views)].pose, 1.0 / (1 + j), j)
                 for j in range(n)]
        cands[0] = Candidate(pose, 1.0, i)
        ms = (time.perf_counter() - t0) * 1000.0
        return PoseEstimate(pose, 1.0 if i is not None else 0.5,
                            np.array([w * 0.25, h * 0.25, w * 0.75, h * 0.75]), cands,
                            {"oracle": ms, "total": ms})


@register("test-kept")
class KeptOracleEstimator(OracleEstimator):
    """`test-oracle` whose image index is a kept preparation (`prepared_key`): saved to the
    store at upload and read back by a replica that prepares the object later (its build is
    then counted with trigger "disk")."""

    def __init__(self, support, options=None) -> None:
        if options is not None and options.prepared is not None:
            Estimator.__init__(self, support, options)
            self.prepared = options.prepared
        else:
            super().__init__(support, options)
            self.prepared = self.index
        self.index = dict(self.prepared)

    @classmethod
    def prepared_key(cls) -> str:
        return "test-kept-1"

    def save_prepared(self, f) -> None:
        f.write(json.dumps(self.prepared).encode())

    @classmethod
    def load_prepared(cls, f) -> dict:
        doc = json.loads(f.read())
        if not isinstance(doc, dict):
            raise ValueError("not an image index")
        return doc
