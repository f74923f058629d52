"""The simulated plants served over OPC UA: their values are the project's simulator's, and an
OPC UA client can drive the manual clock (``Plants.Advance``)."""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest
import torch
from asyncua import Client, ua
from conftest import free_port
from opcua_helpers import ThreadedPlant

from clients.opcua.plant import SimulatedPlants
from training.simulate import DEFAULT_PRIOR, sample_instances


@pytest.mark.parametrize("kind", ["prbs", "operating"])
def test_the_first_chunk_is_the_simulators(kind):
    sim = SimulatedPlants(3, kind, seed=4, chunk=50)
    ref = sample_instances(3, 50, torch.Generator().manual_seed(4),
                           dataclasses.replace(DEFAULT_PRIOR, inputs=kind))
    got = [sim.step() for _ in range(50)]
    np.testing.assert_array_equal(np.stack([g[0] for g in got], 1), ref["u"].numpy())
    np.testing.assert_array_equal(np.stack([g[1] for g in got], 1), ref["y"][..., 0].numpy())
    np.testing.assert_array_equal(np.stack([g[2] for g in got], 1), ref["x"].numpy())
    for _ in range(60):  # into the next chunk: the state goes on, in the physical range
        u, y, x = sim.step()
        assert np.all(np.isfinite(x)) and np.all(x[:, 0] > 0) and np.all(x[:, 1] > 0)


def test_an_opc_ua_client_drives_the_manual_clock():
    plant = ThreadedPlant(n=2, port=free_port(), seed=2, f200_unit="t/h")
    plant.start()
    try:
        async def drive():
            async with Client(plant.srv.url) as c:
                ns = await c.get_namespace_index("urn:evap-metafilter:plants")
                folder = c.get_node(ua.NodeId("Plants", ns))
                before = await c.get_node(f"ns={ns};s=Plant2.P2").read_data_value(
                    raise_on_bad_status=False)
                k = await folder.call_method(ua.NodeId("Plants.Advance", ns),
                                             ua.Variant(3, ua.VariantType.UInt32))
                values = [await c.get_node(f"ns={ns};s=Plant2.{n}").read_value()
                          for n in ("P100", "F200", "P2")]
                return before, k, values

        before, k, values = asyncio.run(drive())
        assert before.StatusCode.name == "BadWaitingForInitialData"  # no sample yet
        assert k == 2  # samples 0, 1, 2
        _, u, y, _ = plant.step_at(1, plant.last_time())
        assert values == [u[0], u[1] * 60.0 / 1000.0, y]  # F200 served in t/h
    finally:
        plant.close()
