"""A search over as many bags as the ten BROAD trials reads each bag once per process."""

from estimator import tune


def test_ten_bags_are_read_once_over_rounds(tmp_path, monkeypatch):
    paths = []
    for i in range(10):
        p = tmp_path / f'bag{i}'
        p.mkdir()
        paths.append(str(p))
    reads = []

    class FakeBag:
        def __init__(self, path, node_settings):
            self.path = path
            self.node_settings = node_settings

    def fake_prepare(path, node_settings=None):
        reads.append(str(path))
        return FakeBag(str(path), node_settings)

    monkeypatch.setattr(tune, 'prepare_bag', fake_prepare)
    monkeypatch.setattr(tune, 'score_sets', lambda bag, sets, mode: [len(sets)])
    monkeypatch.setattr(tune, '_BAG_CACHE', type(tune._BAG_CACHE)())
    for _ in range(3):  # three rounds, each task of a round in the Evaluator's order
        for p in paths:
            for mode in ('9d', '6d'):
                assert tune.score_task(p, [None, None], mode) == [2]
    assert sorted(reads) == sorted(paths)


def test_more_bags_than_the_cache_are_read_again(tmp_path, monkeypatch):
    reads = []
    monkeypatch.setattr(tune, 'prepare_bag',
                        lambda path, node_settings=None: reads.append(path) or
                        type('B', (), {'path': path, 'node_settings': node_settings})())
    monkeypatch.setattr(tune, '_BAG_CACHE', type(tune._BAG_CACHE)())
    n = tune.BAG_CACHE_SIZE + 1
    for _ in range(2):
        for i in range(n):
            tune.cached_bag(str(tmp_path / f'b{i}'))
    assert len(reads) == 2 * n  # the least recently used goes first: the limit is real
