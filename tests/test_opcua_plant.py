"""The simulated plants served over OPC UA: their values are the project's simulator's, for
either built-in class, their nodes are named after the class's variables, the map they write
is one the bridge reads, and an OPC UA client can drive the manual clock (``Plants.Advance``)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
import torch
from asyncua import Client, ua
from conftest import free_port
from opcua_helpers import ThreadedPlant

from clients.opcua import mapfile
from clients.opcua.plant import PlantServer, SimulatedPlants, main, write_map
from training.simulate import class_prior, sample_instances

NAMESPACE = "urn:evap-metafilter:plants"


@pytest.mark.parametrize("plant, kind", [("evaporator", "prbs"), ("evaporator", "operating"),
                                         ("quadruple_tank", "prbs")])
def test_the_first_chunk_is_the_simulators(plant, kind):
    sim = SimulatedPlants(3, kind, seed=4, chunk=50, plant=plant)
    ref = sample_instances(3, 50, torch.Generator().manual_seed(4),
                           class_prior(plant, inputs=kind))
    got = [sim.step() for _ in range(50)]
    np.testing.assert_array_equal(np.stack([g[0] for g in got], 1), ref["u"].numpy())
    np.testing.assert_array_equal(np.stack([g[1] for g in got], 1), ref["y"].numpy())
    np.testing.assert_array_equal(np.stack([g[2] for g in got], 1), ref["x"].numpy())
    for _ in range(60):  # into the next chunk: the state goes on, finite and of the class's size
        u, y, x = sim.step()
        assert (u.shape, y.shape, x.shape) == ((3, sim.cls.nu), (3, sim.cls.ny), (3, sim.cls.nx))
        assert np.all(np.isfinite(x)) and np.all(x > 0)


def test_a_quadruple_tank_server_publishes_the_simulators_values():
    """Over OPC UA (a real client of the real server), sample after sample: each node holds
    what training.simulate draws for the same seed (the plants' one input kind gets the seed
    itself), and the nodes are named after the class's variables."""
    n, steps, seed = 2, 6, 13
    ref = sample_instances(n, 500, torch.Generator().manual_seed(seed),
                           class_prior("quadruple_tank", inputs="steps"))
    plant = ThreadedPlant(n=n, port=free_port(), inputs=("steps",), seed=seed,
                          plant="quadruple_tank")
    plant.start()
    names = ["v1", "v2", "y1", "y2", "h1_true", "h2_true", "h3_true", "h4_true"]
    try:
        async def read_all():
            async with Client(plant.srv.url) as c:
                ns = await c.get_namespace_index(NAMESPACE)
                children = await c.get_node(ua.NodeId("Plant2", ns)).get_children()
                browsed = {(await ch.read_browse_name()).Name for ch in children}
                got = []
                for _ in range(steps):
                    plant.advance()
                    got.append([[await c.get_node(f"ns={ns};s=Plant{i + 1}.{name}").read_value()
                                 for name in names] for i in range(n)])
                return browsed, np.array(got)  # (steps, n, 8)

        browsed, got = asyncio.run(read_all())
    finally:
        plant.close()
    assert browsed == {*names, "h1_hat", "h2_hat", "h3_hat", "h4_hat", "h1_std", "h2_std",
                       "h3_std", "h4_std", "in_support", "k", "status", "gaps"}
    want = torch.cat([ref["u"], ref["y"], ref["x"]], dim=-1)[:, :steps]  # (n, steps, 8)
    np.testing.assert_array_equal(got.transpose(1, 0, 2), want.numpy())


def test_the_evaporators_nodes_keep_their_names():
    srv = PlantServer(n=1, port=free_port())
    assert srv.read_nodes == ("P100", "F200", "P2", "X2_true", "P2_true")
    assert list(srv.write_nodes) == ["X2_hat", "P2_hat", "X2_std", "P2_std", "in_support", "k",
                                     "status", "gaps"]


def test_the_written_map_names_the_class_and_the_bridge_reads_it(tmp_path):
    srv = PlantServer(n=2, port=4840, plant="quadruple_tank")
    path = tmp_path / "map.toml"
    write_map(path, srv, "http://127.0.0.1:8000", "ekf", 5.0, "qt")
    text = path.read_text()
    assert 'plant = "quadruple_tank"' in text and "h4 [cm]; one standard deviation" in text
    cfg = mapfile.load(path)
    p = cfg.plants[1]
    assert (p.session, p.plant, p.backend) == ("qt2", "quadruple_tank", "ekf")
    assert [n.node for n in p.u] == ["ns=2;s=Plant2.v1", "ns=2;s=Plant2.v2"]
    assert [n.node for n in p.y] == ["ns=2;s=Plant2.y1", "ns=2;s=Plant2.y2"]
    assert p.x_hat == tuple(f"ns=2;s=Plant2.h{j}_hat" for j in (1, 2, 3, 4))
    assert p.x_std == tuple(f"ns=2;s=Plant2.h{j}_std" for j in (1, 2, 3, 4))
    # The evaporator's map: its class named, F200 in t/h scaled back to kg/min.
    evap = PlantServer(n=1, port=4840, f200_unit="t/h")
    write_map(path, evap, "http://127.0.0.1:8000", None, 1.0, "plant")
    p = mapfile.load(path).plants[0]
    assert p.plant == "evaporator" and p.u[1].scale == 1000.0 / 60.0
    assert p.x_hat == ("ns=2;s=Plant1.X2_hat", "ns=2;s=Plant1.P2_hat")


def test_f200_unit_is_the_evaporators_only(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--plant", "quadruple_tank", "--f200-unit", "t/h", "--port", str(free_port())])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--f200-unit is the evaporator's" in err and "v1 [V], v2 [V]" in err
    with pytest.raises(SystemExit):
        main(["--plant", "no_such_class"])
    assert "unknown plant class 'no_such_class'" in capsys.readouterr().err


def test_an_opc_ua_client_drives_the_manual_clock():
    plant = ThreadedPlant(n=2, port=free_port(), seed=2, f200_unit="t/h")
    plant.start()
    try:
        async def drive():
            async with Client(plant.srv.url) as c:
                ns = await c.get_namespace_index(NAMESPACE)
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
        assert values == [u[0], u[1] * 60.0 / 1000.0, y[0]]  # F200 served in t/h
    finally:
        plant.close()
