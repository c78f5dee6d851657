"""`saavn up` picks every child's port before any child binds one: the picker must never hand one out twice."""

from services.app import cluster


def test_port_picker_never_repeats_a_port_the_os_offers_twice(monkeypatch):
    offered = iter([5000, 5001, 5000, 5001, 5002])
    monkeypatch.setattr(cluster, "free_port", lambda: next(offered))
    pick = cluster.port_picker()
    assert [pick(), pick(), pick()] == [5000, 5001, 5002]
