"""The pure parts of services/netns.py: names, subnet choice, `ip` output and owner files."""

from __future__ import annotations

from ipaddress import IPv4Interface, IPv4Network

import pytest

from services.netns import (
    BlockAddresses,
    NetnsError,
    Owner,
    PairNames,
    block_addresses,
    choose_block,
    format_owner,
    parse_ipv4_networks,
    parse_netns_list,
    parse_owner,
    parse_proc_start_ticks,
    tag_of_namespace,
)


def test_pair_names() -> None:
    """A tag gives the namespaces dkb-<tag>-veh/base and interfaces that fit IFNAMSIZ."""
    n = PairNames(tag="0123abcd")
    assert n.namespaces() == ("dkb-0123abcd-veh", "dkb-0123abcd-base")
    assert (n.interface("vehicle"), n.interface("base")) == ("dkb0123abcdv", "dkb0123abcdb")
    assert (n.host_interface, n.host_peer_interface) == ("dkb0123abcdh", "dkb0123abcdr")
    longest = PairNames(tag="z" * 10)
    ifnames = [longest.interface("vehicle"), longest.interface("base"),
               longest.host_interface, longest.host_peer_interface]
    assert all(len(i) <= 15 for i in ifnames)
    assert len(set(ifnames)) == 4


@pytest.mark.parametrize("tag", ["", "ABC", "a-b", "a" * 11, "a b", "ä"])
def test_pair_names_refuse_bad_tags(tag: str) -> None:
    """A tag that is empty, too long or not [0-9a-z] is refused, naming the tag."""
    with pytest.raises(ValueError, match="netns tag"):
        PairNames(tag=tag)


@pytest.mark.parametrize(("name", "tag"), [
    ("dkb-0123abcd-veh", "0123abcd"),
    ("dkb-x-base", "x"),
    ("dkb-0123abcd-probe", None),
    ("dkb-0123abcd", None),
    ("other-0123abcd-veh", None),
    ("dkb-ABC-veh", None),
    ("dkb--veh", None),
])
def test_tag_of_namespace(name: str, tag: str | None) -> None:
    """Only a pair's own namespace names give a tag (a sweep touches nothing else)."""
    assert tag_of_namespace(name) == tag
    if tag is not None:
        assert name in PairNames(tag=tag).namespaces()


@pytest.mark.parametrize(("used", "want"), [
    ([], "10.231.0.0/29"),
    (["127.0.0.0/8", "192.0.2.0/24"], "10.231.0.0/29"),
    (["10.231.0.0/29"], "10.231.1.0/29"),
    (["10.231.0.4/30"], "10.231.1.0/29"),  # the host-link half taken counts too
    (["10.231.0.0/29", "10.231.1.0/29", "10.231.3.0/29"], "10.231.2.0/29"),
    (["10.231.0.0/23"], "10.231.2.0/29"),  # a wider host network covers several
    (["10.0.0.0/8"], None),  # the whole pool in use on the host
    (["10.231.5.8/29"], "10.231.0.0/29"),
])
def test_choose_block(used: list[str], want: str | None) -> None:
    """The first 10.231.N.0/29 that overlaps no network in use; none left is an error."""
    nets = [IPv4Network(u) for u in used]
    if want is None:
        with pytest.raises(NetnsError, match="no free /29"):
            choose_block(nets)
    else:
        assert choose_block(nets) == IPv4Network(want)


def test_choose_block_small_pool() -> None:
    """A pool narrower than /24 is cut into consecutive /29s."""
    pool = IPv4Network("10.9.9.0/28")
    assert choose_block([IPv4Network("10.9.9.0/30")], pool) == IPv4Network("10.9.9.8/29")


def test_block_addresses() -> None:
    """Base .1 and vehicle .2 on one /30, the host link's ends .5 and .6 on the next."""
    addrs = block_addresses(IPv4Network("10.231.7.0/29"))
    assert addrs == BlockAddresses(base=IPv4Interface("10.231.7.1/30"),
                                   vehicle=IPv4Interface("10.231.7.2/30"),
                                   host=IPv4Interface("10.231.7.5/30"),
                                   host_peer=IPv4Interface("10.231.7.6/30"))
    assert addrs.side("base") == addrs.base and addrs.side("vehicle") == addrs.vehicle
    with pytest.raises(ValueError, match=r"10\.231\.7\.0/30"):
        block_addresses(IPv4Network("10.231.7.0/30"))


def test_parse_netns_list() -> None:
    """Names with and without `(id: N)`; blank lines skipped."""
    text = "dkb-ab-base (id: 1)\ndkb-ab-veh (id: 0)\n\nplain\n"
    assert parse_netns_list(text) == ["dkb-ab-base", "dkb-ab-veh", "plain"]
    assert parse_netns_list("") == []


def test_parse_ipv4_networks() -> None:
    """Every `inet` address of `ip -o -4 addr` as its network."""
    text = (
        "1: lo    inet 127.0.0.1/8 scope host lo\\       valid_lft forever preferred_lft forever\n"
        "4: eth0    inet 192.0.2.2/24 brd 192.0.2.255 scope global eth0\\       valid_lft forever\n"
        "5: wg0    inet 10.231.4.9/16 scope global wg0\n"
    )
    assert parse_ipv4_networks(text) == [IPv4Network("127.0.0.0/8"),
                                         IPv4Network("192.0.2.0/24"),
                                         IPv4Network("10.231.0.0/16")]


STAT = ("4242 (python3) S 1 4242 4242 0 -1 4194560 1200 0 0 0 10 3 0 0 20 0 4 0 "
        "929899 31000000 4000 18446744073709551615 1 1 0 0 0 0 0 16781312 2 0 0 0 17 1 0 0")


@pytest.mark.parametrize(("stat", "ticks"), [
    (STAT, 929899),
    (STAT.replace("(python3)", "(a b) c)"), 929899),  # a name with spaces and ')'
])
def test_parse_proc_start_ticks(stat: str, ticks: int) -> None:
    """Field 22 of /proc/PID/stat, counted after the command name's closing parenthesis."""
    assert parse_proc_start_ticks(stat, "/proc/4242/stat") == ticks


@pytest.mark.parametrize("stat", ["", "4242 (python3) S 1 2", "no parenthesis at all here"])
def test_parse_proc_start_ticks_refuses(stat: str) -> None:
    """A line that is not /proc/PID/stat is an error naming the file."""
    with pytest.raises(ValueError, match="/proc/4242/stat"):
        parse_proc_start_ticks(stat, "/proc/4242/stat")


OWNER = Owner(pid=4242, start_ticks=929899, boot_id="0a0f-8e4",
              block=IPv4Network("10.231.3.0/29"))


def test_owner_round_trip() -> None:
    """An owner file reads back as the owner written."""
    assert parse_owner(format_owner(OWNER), "f.json") == OWNER


@pytest.mark.parametrize(("text", "what"), [
    ("", "not JSON"),
    ("[1, 2]", "JSON object"),
    ('{"start_ticks": 1, "boot_id": "b", "block": "10.231.0.0/29"}', "pid"),
    ('{"pid": 0, "start_ticks": 1, "boot_id": "b", "block": "10.231.0.0/29"}', "pid"),
    ('{"pid": true, "start_ticks": 1, "boot_id": "b", "block": "10.231.0.0/29"}', "pid"),
    ('{"pid": 5, "start_ticks": -1, "boot_id": "b", "block": "10.231.0.0/29"}', "start_ticks"),
    ('{"pid": 5, "start_ticks": "9", "boot_id": "b", "block": "10.231.0.0/29"}', "start_ticks"),
    ('{"pid": 5, "start_ticks": 9, "boot_id": "", "block": "10.231.0.0/29"}', "boot_id"),
    ('{"pid": 5, "start_ticks": 9, "boot_id": "b", "block": "10.231.0.1/29"}', "block"),
    ('{"pid": 5, "start_ticks": 9, "boot_id": "b"}', "block"),
])
def test_parse_owner_refuses(text: str, what: str) -> None:
    """A malformed owner file is an error naming the file and the field."""
    with pytest.raises(ValueError, match=f"/run/dkb/netns/ab.json: .*{what}"):
        parse_owner(text, "/run/dkb/netns/ab.json")
