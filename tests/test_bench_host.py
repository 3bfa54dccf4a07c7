"""The benchmarks' steal meter reads the hypervisor's share of the cores from /proc/stat."""

from pathlib import Path

from tools.bench.host import StealMeter, cpu_jiffies, steal_text


def _stat(path: Path, user: int, steal: int, idle: int) -> None:
    line = f"{user} 0 100 {idle} 10 0 5 {steal} 7 0"
    path.write_text(f"cpu  {line}\ncpu0 {line}\n")


def test_steal_share_is_the_stolen_part_of_the_ticks_between_two_reads(tmp_path: Path) -> None:
    stat = tmp_path / "stat"
    _stat(stat, user=1000, steal=50, idle=5000)
    assert cpu_jiffies(stat) == (50, 1000 + 100 + 5000 + 10 + 5 + 50)  # guest (7) is inside user
    meter = StealMeter(stat)
    _stat(stat, user=1300, steal=150, idle=5600)  # 300 + 600 + 100 ticks passed, 100 of them stolen
    assert meter.share() == 100 / 1000
    assert steal_text(meter.share()) == "host steal 10.0 %"


def test_no_steal_column_or_no_ticks_gives_unknown(tmp_path: Path) -> None:
    stat = tmp_path / "stat"
    stat.write_text("cpu  1 2 3 4\n")
    assert cpu_jiffies(stat) is None
    assert StealMeter(stat).share() is None
    _stat(stat, user=1, steal=0, idle=1)
    assert StealMeter(stat).share() is None  # no tick between the two reads
    assert steal_text(None) == "host steal unknown"
    assert cpu_jiffies(tmp_path / "missing") is None
