from models.unionfind import UnionFind


def test_sets_join_and_are_named_by_their_smallest_member() -> None:
    uf = UnionFind([5, 3, 9, 1])
    uf.union(9, 3)
    uf.union(5, 9)
    assert uf.find(5) == uf.find(9) == uf.find(3) == 3
    assert uf.find(1) == 1
    assert uf.groups() == [[1], [3, 5, 9]]
    uf.union(1, 5)  # a chain through the middle: every member moves to the new smallest root
    assert {uf.find(i) for i in (1, 3, 5, 9)} == {1}
    assert uf.find(42) == 42 and uf.groups()[-1] == [42]  # an unseen item is its own set


def test_a_copy_is_joined_on_its_own() -> None:
    uf = UnionFind([1, 2, 3])
    other = uf.copy()
    other.union(2, 3)
    assert uf.groups() == [[1], [2], [3]]
    assert other.groups() == [[1], [2, 3]]
