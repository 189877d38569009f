"""gRPC services of pointsss: the bake service and the evaluation worker.

The servicers are thin adapters over the in-process functions
(``pointsss.bake``, ``pointsss.evaluate``); contracts are in
``proto/pointsss/rpc/v1``. ``pointsss serve bake|evaluate`` starts one,
``pointsss.services.client`` talks to them.
"""
