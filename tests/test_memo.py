"""capture.runtime.memo: once per process, keyed by what went in."""
import numpy as np

from capture.runtime import memo


def test_once_makes_each_key_once_and_keeps_a_few_of_each_kind():
    memo.forget()
    calls = []

    def make(n):
        calls.append(n)
        return n * 10

    assert [memo.once("test", (n,), lambda n=n: make(n)) for n in (1, 1, 2, 1)] == [10, 10, 20, 10]
    assert calls == [1, 2]
    for n in range(memo.PER_KIND):  # past PER_KIND of a kind, the oldest goes
        memo.once("test", (100 + n,), lambda n=n: make(100 + n))
    memo.once("other", (1,), lambda: make(-1))  # another kind keeps its own
    memo.once("test", (1,), lambda: make(1))
    assert calls.count(1) == 2 and calls.count(-1) == 1
    memo.forget()
    memo.once("other", (1,), lambda: make(-1))
    assert calls.count(-1) == 2


def test_digest_tells_arrays_apart_by_content_and_order():
    a, b = np.arange(6.0), np.arange(6.0)[::-1]
    assert memo.digest(a, b) == memo.digest(a.copy(), b.copy())  # a strided view hashes as its contents
    assert memo.digest(a, b) != memo.digest(b, a) and memo.digest(a) != memo.digest(a.astype(np.float32))
