"""The hall of fame: the best distinct reward trees seen during a search, and their
complexity–error front (the shape PySR users know)."""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

from iil_studio.symbolic.tree import HierarchicalReward, Reward, Tree, as_tree


def reward_key(reward: Reward) -> str:
    """A text key that identifies a reward exactly (prefix forms of all its trees)."""
    if isinstance(reward, HierarchicalReward):
        return "HI " + reward.hi.prefix() + " | " + " | ".join(t.prefix() for t in reward.lo)
    return reward.prefix()


@dataclass(order=True)
class Entry:
    """One remembered reward with its training signal."""

    r: float
    key: str = field(compare=False)
    reward: Reward = field(compare=False)
    iteration: int = field(compare=False, default=0)

    @property
    def length(self) -> int:
        """Tokens of the executable (flattened) tree: the complexity on the front."""
        return len(as_tree(self.reward))


class HallOfFame:
    """Keeps the ``size`` best distinct rewards by training signal.

    :param size: number of entries kept.
    """

    def __init__(self, size: int = 20) -> None:
        if size < 1:
            raise ValueError(f"a hall of fame keeps at least one reward, got size {size}")
        self.size = size
        self._heap: list[Entry] = []  # min-heap: the worst kept entry is first
        self._keys: set[str] = set()
        self._front: dict[int, Entry] = {}  # best entry per length

    def add(self, reward: Reward, r: float, iteration: int = 0) -> bool:
        """Offer one reward; returns True if it entered the hall of fame."""
        key = reward_key(reward)
        entry = Entry(float(r), key, reward, iteration)
        best_at_len = self._front.get(entry.length)
        if best_at_len is None or entry.r > best_at_len.r:
            self._front[entry.length] = entry
        if key in self._keys:
            return False
        if len(self._heap) < self.size:
            heapq.heappush(self._heap, entry)
        elif entry.r > self._heap[0].r:
            self._keys.discard(heapq.heapreplace(self._heap, entry).key)
        else:
            return False
        self._keys.add(key)
        return True

    @property
    def worst_r(self) -> float:
        """Training signal of the worst kept entry (-inf while not full)."""
        return self._heap[0].r if len(self._heap) >= self.size else -float("inf")

    @property
    def best(self) -> Entry | None:
        """The entry with the highest training signal."""
        return max(self._heap) if self._heap else None

    def entries(self) -> list[Entry]:
        """Entries, best first."""
        return sorted(self._heap, reverse=True)

    def front(self) -> list[Entry]:
        """The complexity–error front: for each length, the best entry, keeping only
        lengths where it beats every shorter one."""
        out: list[Entry] = []
        for length in sorted(self._front):
            e = self._front[length]
            if not out or e.r > out[-1].r:
                out.append(e)
        return out

    def __len__(self) -> int:
        return len(self._heap)

    def __contains__(self, reward: Tree | HierarchicalReward) -> bool:
        return reward_key(reward) in self._keys
