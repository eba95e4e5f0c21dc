"""Builds are canonical: the same mesh and depth give the same file, byte for byte, as
the builder of commit 237cdad gave (before the build-speed work of issue 19).

The hashes below were made by that commit's ``build_mesh`` (default options) on the
shared meshes; a change to the builder that moves a byte of any of them fails here.
Depths 8-10 run in the default suite, 11 and 12 with the slow cases.
"""

from __future__ import annotations

import hashlib

import pytest

from svdag_service.builder.pipeline import BuildOptions, build_mesh
from tests.paths import MESHES

SHA256 = {
    "stanford_bunny.obj@8": "9db9896f3422b255b79ecebb3812d6aa95206c2637a87dafcdddcca5066ce399",
    "stanford_bunny.obj@9": "90391bf8265ca65ef28a471c6ed91028ef88936f49d9f21cd93754445404495e",
    "stanford_bunny.obj@10": "82f6b0d3627478d34f3df05f148f08767efd69139ff628313c5ce5d2c6b98633",
    "stanford_bunny.obj@11": "81c63e589e220b1192fb26e925218b954f1ce26da3b847eec1e2bd6a2d14fe02",
    "stanford_bunny.obj@12": "6a3f993a15714a35dfa9bdb5dd8f3f8796b9a808682ad41ab12dae48a2658780",
    "sponza_decimated.obj@8": "3950c8facc23e22dd48cb66f62e591c3b11370ae6287220f10f810ee4842b8d4",
    "sponza_decimated.obj@9": "cb44e53aaf007a8617af5ab378ee25efa2ca66df1559c9a614b82064a751bd3a",
    "sponza_decimated.obj@10": "49e8bed4eef5f1ffd15d8cd1a5915a5b80293018a97bf3eef594185d3c869beb",
    "sponza_decimated.obj@11": "e30388fda1f49b47536da0ba1a1dac7f400c24daad4ebc808bf115f778b508f7",
    "sponza_decimated.obj@12": "3e26472b39c07a99295498aed7329f83e5a9d3667408a61f68c896fb4b8b8d5c",
    "fandisk.obj@8": "7d17bb17b7c9cf6b3f820a92f27a2abdc0fd94fe0af43109f248885feabdc719",
    "fandisk.obj@9": "3afab1733cbbce567f2a352060736badefcdd0040a8dc152c0fe83f45b58a128",
    "fandisk.obj@10": "ccd9ce635a9e532f3ba2b75b3ecb5ec28115ea43aec7f4c64888788501703931",
    "fandisk.obj@11": "9fcaf3b1ad577c971a4fedeccc07592878021988233d6f7c5a2c47baa0d66037",
    "fandisk.obj@12": "8fe26d297241a01be1826172d94b874ee002fbd6edd5924ffae8d259e8f9b8cc",
    "teapot.obj@8": "caa231f03edeb2abb8f89035832bca734d65917c9e4c3aeaf1593ca3e6069545",
    "teapot.obj@9": "bbd656a709fa34e9111401427f5577edadba2756cee884d6f865a0f75fb059f5",
    "teapot.obj@10": "9bdbabadb9e2848ade3220df240d9bbac4c1ec5c1a1a90f986273575fde00c9e",
    "teapot.obj@11": "eb98382d1626931f1cff5511363ff63bc51bdcc9b98002d3c49c19deedddfd19",
    "teapot.obj@12": "d24f41162c460fc6fcecedc6f5d3675cf2ed94fe41d4156fc0509ba948e19229",
    "suzanne.obj@8": "004e4ce537be037d4ece07015dbb8ca22b668bcb98095b95452e92958583bb47",
    "suzanne.obj@9": "23d0f9002b2fc9105648053e2571c0c7fcbaae5f080c67eed7e2fd9c3b895c52",
    "suzanne.obj@10": "9651cea1d92a62d44db683a6b0f798b0b726223e4d944202825e08f7d2c58428",
    "suzanne.obj@11": "9c4c1985b4251cc3e121a9322ba7f5fc84b6f06d8bb77849f87aab1e7dee7269",
    "suzanne.obj@12": "71f1000adde592d7f1d6e78bf8416430c1719b0586610bb55e3f1cf65c531b13",
    "adis16480.stl@8": "9f462e961f67fae87d979b8470804d060039d9502e9cdc88db236790d1d0c22d",
    "adis16480.stl@9": "29a0cd01bf30074fcff71f9b2621827b4acac2b009a1f8c32740743c73707d64",
    "adis16480.stl@10": "8e132765797bdf2ab785761793815894bdd31c7043cb8b4612fa27e51dddf095",
    "adis16480.stl@11": "5f5767ec76fde0898bc9a992f2c531d2774a2c69ab603c4506a4ec8dae381e63",
    "adis16480.stl@12": "83e7a0776785fe8d622596750e4ba60d109023d184bd1d02693407c816fdf959",
}


def _cases() -> list[object]:
    cases: list[object] = []
    for key in SHA256:
        name, depth = key.rsplit("@", 1)
        marks = [pytest.mark.slow] if int(depth) > 10 else []
        cases.append(pytest.param(name, int(depth), marks=marks, id=key))
    return cases


@pytest.mark.parametrize(("name", "depth"), _cases())
def test_build_is_byte_identical_to_the_pinned_builder(name: str, depth: int) -> None:
    result = build_mesh(MESHES / name, BuildOptions(depth=depth))
    assert hashlib.sha256(result.data).hexdigest() == SHA256[f"{name}@{depth}"]
