//! Public-API checks of `topodiffuser::metrics`, complementing the hand-computed unit tests in
//! `src/metrics.rs`.
//!
//! `numpy_reference_cases`: six scenes whose expected values were produced by running the
//! upstream evaluation logic (EI-Nav/TopoDiffuser `HeatMapDataset.generate_prediction_dicts` with
//! lidardet's `interp_l2_distance` / `hausdorff_dist`) under numpy 2.4.6 and scipy 1.17.1, and the
//! paper definitions under numpy. Every f64 is stored as its bit pattern and compared exactly.
//! The cases cover: ground truth heading forward (Y axis), heading left/backwards so that the
//! resampled coordinate decreases along the ground truth (numpy's interp on a decreasing `xp`),
//! heading backwards, a standing car (all-zero ground truth) and one with millimetre jitter;
//! predictions with noise large enough to be non-monotonic; K = 1..5; upstream hits that the
//! paper definition does not count. The same comparison passed on 3,000 random scenes when
//! these were generated (see docs/METRICS.md); `train/metrics_reference.py` recomputes these six
//! with numpy and scipy and checks every bit pattern.

use topodiffuser::metrics::{hausdorff, scene_metrics, upstream_lateral, MetricOptions, MetricVariant, MetricsAccumulator};

struct NumpyCase {
    gt: &'static [[u64; 2]],
    preds: &'static [&'static [[u64; 2]]],
    /// Per sample: upstream lateral ADE, FDE, MAX, then the Hausdorff distance.
    per_sample: &'static [[u64; 4]],
    /// Upstream greedy result: ADE, FDE, HD.
    upstream: [u64; 3],
    upstream_hit: bool,
    upstream_selected: usize,
    /// Paper: minADE, minFDE, min HD.
    paper: [u64; 3],
    paper_hit: bool,
}

fn traj(t: &[[u64; 2]]) -> Vec<[f64; 2]> {
    t.iter().map(|p| [f64::from_bits(p[0]), f64::from_bits(p[1])]).collect()
}

#[rustfmt::skip]
const CASES: &[NumpyCase] = &[
    NumpyCase {
        gt: &[[0x0000000000000000, 0x0000000000000000], [0x3c6baa76f5e27a6e, 0x3fc914b890b1d988], [0xbfc14c640cb44116, 0x3fd59ef537db517e], [0xbfd52cc25dbe0f92, 0x3fd63b0b30dcdee3], [0xbfdeaa42a9820a97, 0x3fcc10f98e9755a1], [0xbfdfe21018da61c0, 0x3f98d4df64353740], [0xbfd8281bfaa044d7, 0xbfc0a6b53fb84a7d], [0xbfc77fbac268a64d, 0xbfc44c4572df5f3a]],
        preds: &[
            &[[0x3fdef98b00000000, 0xbfed8324c0000000], [0xbfed55d560000000, 0xbffbbdd120000000], [0xbff96fa1e0000000, 0x3ff0531640000000], [0xc0051f5ea0000000, 0x3ff1dea460000000], [0xbff39ab700000000, 0xbff17def40000000], [0xc0008e88a0000000, 0xbfe6cf6e00000000], [0xbff810c2c0000000, 0xbfee2cfdc0000000], [0xc0009a8160000000, 0xbfe7cc1880000000]],
            &[[0xc00421faa0000000, 0xc001f7bd80000000], [0xbff8dbdd40000000, 0x3fb659da60000000], [0xc0092b3920000000, 0xbfe459f140000000], [0xc003d01380000000, 0xbff975dcc0000000], [0xbff2550940000000, 0xbff448e2e0000000], [0xbfe0f88780000000, 0xbffb862da0000000], [0xbff80e3100000000, 0xbff54b9be0000000], [0xc003742660000000, 0xbfe1d83fa0000000]],
            &[[0x3ff3bbd620000000, 0x3ff69ff440000000], [0x3ff56dd180000000, 0xbfaa80ca40000000], [0x3ff26785a0000000, 0x3ff35a33e0000000], [0x3ffff7b1c0000000, 0x3fd1aecc20000000], [0x3febc6ace0000000, 0xbfe4ef7e00000000], [0x3ff8755160000000, 0xbfcc0e9be0000000], [0xbfe89a1220000000, 0x3fe43b3b00000000], [0x4002521a20000000, 0xbfeacf8d60000000]],
            &[[0xbff78de1a0000000, 0xbff99f8820000000], [0xbff834f6e0000000, 0xbfd3425aa0000000], [0xbff54c5f60000000, 0xbff3e01a00000000], [0xbfc44e3120000000, 0xbff4421880000000], [0xbfdd1efda0000000, 0xbff9b4aa80000000], [0xc000bd4220000000, 0xc00536c440000000], [0x3ff0d52820000000, 0xbff50bab40000000], [0xbfd618b5e0000000, 0xbff0f2e2c0000000]],
            &[[0xbffbc86860000000, 0xbfd610c000000000], [0xbf90c9f4e0000000, 0xbff38492c0000000], [0xc00c7d7b20000000, 0xbff0d2c020000000], [0xc00c4d77c0000000, 0x3fe60903e0000000], [0xbff90d93a0000000, 0xbff1ec4760000000], [0xc00e146ac0000000, 0xbfe6fdc1c0000000], [0xbfece20240000000, 0xc00a61e2e0000000], [0xbff8f2c280000000, 0xbff9c51cc0000000]],
        ],
        per_sample: &[[0x3fe5c477f4834346, 0x3fe2b90723482832, 0x3fe7cc1880000000, 0x4002b8a5258824f4], [0x3fdfa13e2906868d, 0x3fd98a5c86905063, 0x3fe1d83fa0000000, 0x40081205e6acdc89], [0x3ff7a3c485be5e5b, 0x3ff9297cee5bebe7, 0x3ff9297cee5bebe7, 0x400382212471521e], [0x3ff0e65d9142742f, 0x3fecd2b423482832, 0x3ff430acd77c6fac, 0x400865818d47a167], [0x3ff8c14c7a41a1a5, 0x3ff73b9411a41419, 0x3ff9c51cc0000000, 0x400ac326cee1eb2a]],
        upstream: [0x3ff0e65d9142742f, 0x3fecd2b423482832, 0x400865818d47a167],
        upstream_hit: true,
        upstream_selected: 3,
        paper: [0x3ffbab09766f283d, 0x3fed489f9c74bafc, 0x4002b8a5258824f4],
        paper_hit: false,
    },
    NumpyCase {
        gt: &[[0x0000000000000000, 0x0000000000000000], [0x3c93f0e900000000, 0x3ff213f000000000], [0x3f9d2bf9e0000000, 0x40021333a0000000], [0x3fb5dfcb80000000, 0x400b1a3a80000000], [0x3fc5de03c0000000, 0x40120eca20000000], [0x3fd23708e0000000, 0x40168de4c0000000], [0x3fdb4ed880000000, 0x401b09b1a0000000], [0x3fe31a7ae0000000, 0x401f817620000000]],
        preds: &[
            &[[0xbfee396c40000000, 0xc00c5f29c0000000], [0xbfec2f40a0000000, 0x3fb7a2bac0000000], [0x4002533620000000, 0x40168aae00000000], [0xbfeeb12340000000, 0x3fe54624c0000000], [0xbfe69f3cc0000000, 0x400145ab60000000], [0xc0014c9000000000, 0x4012381160000000], [0xc005bce220000000, 0x401cdca2a0000000], [0xbfd7be16c0000000, 0x401e07c1c0000000]],
        ],
        per_sample: &[[0x3ff4c3a54054247b, 0x3feef98640000000, 0x400938d10af8de24, 0x400d5c55638ab2c1]],
        upstream: [0x3ff4c3a54054247b, 0x3feef98640000000, 0x400d5c55638ab2c1],
        upstream_hit: false,
        upstream_selected: 0,
        paper: [0x400569fc3a077984, 0x3ff092ddaeed6dac, 0x400d5c55638ab2c1],
        paper_hit: false,
    },
    NumpyCase {
        gt: &[[0x0000000000000000, 0x0000000000000000], [0xbfe22c3f80000000, 0xbfe5ac8d60000000], [0xbff3556140000000, 0xbff4957820000000], [0xbffe9c82a0000000, 0xbffd1df240000000], [0xc0056374c0000000, 0xc0022a0180000000], [0xc00bd68d20000000, 0xc005102180000000], [0xc011494de0000000, 0xc00737f0a0000000], [0xc014c0e280000000, 0xc0089a7000000000]],
        preds: &[
            &[[0xc002d95ce0000000, 0xbfd139c300000000], [0xc0106eaae0000000, 0xbffbf96da0000000], [0xc015445300000000, 0x3fe2d50b80000000], [0xc0170c17c0000000, 0x3fc4bdbb40000000], [0xc010240240000000, 0xc008d86020000000], [0xbfd560ce80000000, 0xc0026e9700000000], [0xc023bfa5c0000000, 0xbff773a580000000], [0xc02b2f7860000000, 0xc0025ff540000000]],
            &[[0xbf95211480000000, 0xc0100cf480000000], [0x3fe8a44fe0000000, 0xbff9955300000000], [0x40166003a0000000, 0xc0049f91a0000000], [0x4012d8c420000000, 0x400074b1e0000000], [0xc00a5868c0000000, 0xc0128b6ee0000000], [0x3ff62a04c0000000, 0xc0088a9040000000], [0xc006061ba0000000, 0xc00d646f60000000], [0xc01e0e5320000000, 0xc010bb7600000000]],
            &[[0xc010a86420000000, 0xc019b23660000000], [0xc006b35260000000, 0x4002acec60000000], [0x3fff5e7ce0000000, 0xc00c3f31c0000000], [0xc007b0e520000000, 0xc0036a57e0000000], [0xbfcdcda760000000, 0xc00b728980000000], [0xc01919f500000000, 0xc017445520000000], [0xc004305200000000, 0x4003a7c480000000], [0xc020d12d60000000, 0xc025fdec60000000]],
        ],
        per_sample: &[[0x3feb57d04ccccccd, 0x3fe8e9eb00000000, 0x40025ff540000000, 0x4020e173ae385b78], [0x3ff42ed000000000, 0x3ff1b8f800000000, 0x4010bb7600000000, 0x4018a307494cca41], [0x4020260b60000000, 0x401faea0c0000000, 0x4025fdec60000000, 0x402119a8b1d91573]],
        upstream: [0x3ff42ed000000000, 0x3ff1b8f800000000, 0x4018a307494cca41],
        upstream_hit: false,
        upstream_selected: 1,
        paper: [0x400fe40bf14b547a, 0x40049b838a28bd12, 0x4018a307494cca41],
        paper_hit: false,
    },
    NumpyCase {
        gt: &[[0x0000000000000000, 0x0000000000000000], [0x400234c926870a7e, 0xbfe4a35742d8954a], [0x401078668060ece8, 0xc001087a856dd6bc], [0x4014ed1cc8daf44a, 0xc010dcfabbf73978], [0x4015c287a2c7b4aa, 0xc01a49b94ab585fa], [0x4012d69a2222c1d2, 0xc021a4c2d2e4990a], [0x40094151fdde1700, 0xc02536672e653fcc], [0x3ff079824ae26b0c, 0xc02748047c754096]],
        preds: &[
            &[[0xbff595a880000000, 0x4002f01da0000000], [0xbfc6b242c0000000, 0x3ff85a96e0000000], [0x40101c9d20000000, 0xc0066479c0000000], [0xbfecc89ec0000000, 0xc020a09860000000], [0x401a9144e0000000, 0xc00c03d600000000], [0x4011f06d20000000, 0xc01dc89040000000], [0x3ff4b54320000000, 0xc028821cc0000000], [0xbff837e5a0000000, 0xc02365d740000000]],
            &[[0x3fefb58a60000000, 0xbff558c200000000], [0x3ff7a0dac0000000, 0x3fc091c9c0000000], [0x40143958a0000000, 0xc0143b1720000000], [0x4023c4d800000000, 0xc010f5d000000000], [0x40162dbba0000000, 0xc00abc98a0000000], [0x401e118f00000000, 0xc023883b60000000], [0x4012a6e840000000, 0xc02c56b480000000], [0xbfe3485260000000, 0xc03260cf20000000]],
            &[[0x4010e03840000000, 0xc01711b940000000], [0x40143a7800000000, 0xc00c84c680000000], [0x4003c56660000000, 0xc00ad4cb40000000], [0x401ba04960000000, 0xc00a4e09a0000000], [0x4026421140000000, 0xc01947ff00000000], [0x40200c4f00000000, 0xc0263eb800000000], [0x40181956e0000000, 0xc025cdea80000000], [0x3fe8497240000000, 0xc02933da20000000]],
            &[[0x3fea1e7e80000000, 0x3fddd188a0000000], [0x40114fc6e0000000, 0xc0005dcb80000000], [0x4008fd8e80000000, 0xbfc6fbada0000000], [0x3ffb05dee0000000, 0xc017a1fa80000000], [0x40251fd520000000, 0xc02baba760000000], [0x400ebe9820000000, 0xc01c205160000000], [0xbfd0cbdb40000000, 0xc00dc54c20000000], [0xc01390b9a0000000, 0xc01f69e900000000]],
            &[[0x4014091240000000, 0x3ffe702340000000], [0x40045331e0000000, 0xbfcdebc280000000], [0x4004a505c0000000, 0xbfe063cbc0000000], [0x4008ce9e80000000, 0xc015f33260000000], [0x4021e7b080000000, 0xc0242b7c60000000], [0x4012602ba0000000, 0xc021d9a380000000], [0x3fdbcd5040000000, 0xc02015bdc0000000], [0x40065a87c0000000, 0xc030394720000000]],
        ],
        per_sample: &[[0x4003abd76391f2d8, 0x400458b3f5713586, 0x400458b3f5713586, 0x400ec44be90f4383], [0x3ff94acb5d8a4c19, 0x3ffa1dab7ae26b0c, 0x3ffa1dab7ae26b0c, 0x401bbac68bed35f1], [0x3fd2e32176293061, 0x3fd15324ab89ac30, 0x3fe8497240000000, 0x4016c74d9b70482d], [0x400fa0c0e52b8c72, 0x4017af1a32b89ac3, 0x4017af1a32b89ac3, 0x401ed34bdc1e74eb], [0x3ffd0e6d5275b3ea, 0x3ffc3b8d351d94f4, 0x40065a87c0000000, 0x4013a4e5ba9bf0c6]],
        upstream: [0x3ffd0e6d5275b3ea, 0x3ffc3b8d351d94f4, 0x4013a4e5ba9bf0c6],
        upstream_hit: false,
        upstream_selected: 4,
        paper: [0x400855313c2e47e5, 0x3fefefd69945bde5, 0x400ec44be90f4383],
        paper_hit: false,
    },
    NumpyCase {
        gt: &[[0x0000000000000000, 0x0000000000000000], [0x0000000000000000, 0x0000000000000000], [0x0000000000000000, 0x0000000000000000], [0x0000000000000000, 0x0000000000000000], [0x0000000000000000, 0x0000000000000000], [0x0000000000000000, 0x0000000000000000], [0x0000000000000000, 0x0000000000000000], [0x0000000000000000, 0x0000000000000000]],
        preds: &[
            &[[0xbff536e620000000, 0x3fe9418400000000], [0xc00073e440000000, 0xc001be5bc0000000], [0x3fe30716e0000000, 0xc00b1e0140000000], [0xbff9ab95c0000000, 0xc00193f580000000], [0xc011417ac0000000, 0xc011fc0640000000], [0xbfd41c9600000000, 0xbfe6fe0980000000], [0x3fccbb6360000000, 0xc015195720000000], [0xbfdbcf9160000000, 0x3fea537c60000000]],
            &[[0x3ff800e6a0000000, 0xbff3f2d7c0000000], [0xbffebb40e0000000, 0x3fdbe85ee0000000], [0xbff308a5c0000000, 0xc00ea72c80000000], [0xbffb8037e0000000, 0x4002fbbca0000000], [0x3fe68b9000000000, 0x3ffb00a9a0000000], [0xbfee836f40000000, 0x3ff29e0f00000000], [0xbff3e3d340000000, 0xbff6eebb00000000], [0x40184debe0000000, 0x3fe843ad40000000]],
            &[[0xbfab4ae920000000, 0x4000e4e920000000], [0x3ffe86b360000000, 0x4014ba5de0000000], [0xbf995e4220000000, 0xbffd08e340000000], [0x3fde31c920000000, 0x4002cb5880000000], [0x3ff64eef20000000, 0x4015bc3720000000], [0x3ffe2a1d20000000, 0x4010f57380000000], [0xbff79b19a0000000, 0x40117ae900000000], [0x401869d500000000, 0x4010945800000000]],
            &[[0x4004fc7220000000, 0x3fc2aa45a0000000], [0x4019089020000000, 0xc00355d080000000], [0x3ffc247b40000000, 0x3febe4a4e0000000], [0x400e4946a0000000, 0xbff417b700000000], [0x4006017280000000, 0xbfec181fa0000000], [0x40027665a0000000, 0xbfe1087120000000], [0xbfe5e0ce60000000, 0xbfd13b02c0000000], [0x401067d280000000, 0xc004173300000000]],
        ],
        per_sample: &[[0x3fea537c60000000, 0x3fea537c60000000, 0x3fea537c60000000, 0x4018ec87bc66498a], [0x3ff3f2d7c0000000, 0x3ff3f2d7c0000000, 0x3ff3f2d7c0000000, 0x40187e2edb21fb12], [0x40018fd0e08448ad, 0x40018fd0e08448ac, 0x40018fd0e08448ac, 0x401d82ca479a209d], [0x3fc2aa45a0000000, 0x3fc2aa45a0000000, 0x3fc2aa45a0000000, 0x401ad5d9b7cde424]],
        upstream: [0x3fc2aa45a0000000, 0x3fc2aa45a0000000, 0x401ad5d9b7cde424],
        upstream_hit: true,
        upstream_selected: 3,
        paper: [0x4006374ef538f688, 0x3fedc5dbd81b7f45, 0x40187e2edb21fb12],
        paper_hit: false,
    },
    NumpyCase {
        gt: &[[0xbf6c5bf5a0000000, 0xbf86b6a240000000], [0xbf45e8c100000000, 0x3f81e47c00000000], [0xbf70140d20000000, 0xbf629d9f60000000], [0xbf621b6d20000000, 0x3f51f4b8a0000000], [0xbf904ffb80000000, 0xbf6348a940000000], [0xbf817f7e40000000, 0x3f821dc5e0000000], [0xbf7f905020000000, 0x3f77a2c620000000], [0x3f8f387160000000, 0xbf69b09720000000]],
        preds: &[
            &[[0xc0031d25c0000000, 0xbfe2337140000000], [0xbff37cf2e0000000, 0xc006de1940000000], [0xbfd46b2680000000, 0x4007f59a40000000], [0xbffb7f7440000000, 0xbff53362a0000000], [0xc00a203ba0000000, 0xbfd3ebaaa0000000], [0xc00d3784c0000000, 0xc008a224e0000000], [0x3ff45d6860000000, 0xc005844a40000000], [0x3fed18cc60000000, 0x40004b7de0000000]],
            &[[0x3ff4eb1ca0000000, 0x3ff87fe440000000], [0x4012701820000000, 0x3fb6d3f780000000], [0xbfd6aa39e0000000, 0xc00167d500000000], [0x3fec4e2b00000000, 0x400ac7d440000000], [0x400546fb00000000, 0xbff5fe0fc0000000], [0xbfebd7b220000000, 0xbfe050f420000000], [0x3ff5e0af60000000, 0x3fb1c95a00000000], [0x3ff3d18940000000, 0x3ff09fbd80000000]],
            &[[0xc003e0da20000000, 0x3ff4221ce0000000], [0xbff7f429c0000000, 0x3ff315b940000000], [0xbfed7e8600000000, 0x4013f74fe0000000], [0xbfe7ec5760000000, 0x3ff7523a60000000], [0xc014cdd340000000, 0x4000cfbbe0000000], [0xc016ce3e40000000, 0xbff63b3280000000], [0xbfcedf77a0000000, 0x4005d6b460000000], [0xc0016880e0000000, 0xbfffced560000000]],
            &[[0xbfc087b2c0000000, 0x3f836d8940000000], [0x3ffd6a61c0000000, 0x4017022180000000], [0x3ff0451840000000, 0xbfc6becec0000000], [0xbffaf78000000000, 0x3ff3c30c20000000], [0x3fce6817e0000000, 0xbfece6b1e0000000], [0x3fea1eaa00000000, 0xbfec8146e0000000], [0x40060fb180000000, 0x400b5c4e40000000], [0x4005d182c0000000, 0x3fdaa575c0000000]],
            &[[0x3fe3b2b780000000, 0xbfe20dc700000000], [0xbff2461500000000, 0xbfee555660000000], [0xc0075d5e20000000, 0xc008e51ac0000000], [0x3ff297f360000000, 0xbfe55a8860000000], [0x3f96aeb440000000, 0x3ffa7754a0000000], [0xc00e28b5c0000000, 0xbffd0a52c0000000], [0xbfa972c500000000, 0x3fde595440000000], [0xbff1a734e0000000, 0x3ffb4f6600000000]],
        ],
        per_sample: &[[0x4006490f455a4f72, 0x40064998d220687a, 0x40065d611cd2b860, 0x40130d92d9c7001f], [0x3ff892dc8adad43e, 0x3ff88cbc8b900000, 0x3ff8ad5184800000, 0x4012616ef92ff3ce], [0x3fffbbdd15252bc2, 0x3fffc1fd14700000, 0x3fffe43cb7fe7bd1, 0x401768b1acdf60aa], [0x3fd8f6231419e472, 0x3fdbc6fb887df355, 0x3fdbc6fb887df355, 0x40181f5c44866879], [0x3ffb625e4adad43e, 0x3ffb5c3e4b900000, 0x3ffb7cd344800000, 0x401105407c0aa347]],
        upstream: [0x3ffb625e4adad43e, 0x3ffb5c3e4b900000, 0x401105407c0aa347],
        upstream_hit: true,
        upstream_selected: 4,
        paper: [0x400046b314f78dc6, 0x3ff9b6b25149470e, 0x401105407c0aa347],
        paper_hit: false,
    },
];

#[test]
fn numpy_reference_cases() {
    for (n, c) in CASES.iter().enumerate() {
        let gt = traj(c.gt);
        let preds: Vec<Vec<[f64; 2]>> = c.preds.iter().map(|p| traj(p)).collect();
        for (k, p) in preds.iter().enumerate() {
            let r = upstream_lateral(p, &gt).unwrap();
            let h = hausdorff(p, &gt).unwrap();
            let got = [r.errors.ade, r.errors.fde, r.errors.max, h].map(f64::to_bits);
            assert_eq!(got, c.per_sample[k], "case {n} sample {k}");
        }
        let up = scene_metrics(&preds, &gt, &MetricOptions::upstream()).unwrap();
        assert_eq!([up.ade, up.fde, up.hd].map(f64::to_bits), c.upstream, "case {n} upstream");
        assert_eq!(up.hit, c.upstream_hit, "case {n} upstream hit");
        assert_eq!(up.selected, Some(c.upstream_selected), "case {n} upstream selection");
        let pa = scene_metrics(&preds, &gt, &MetricOptions::paper()).unwrap();
        assert_eq!([pa.ade, pa.fde, pa.hd].map(f64::to_bits), c.paper, "case {n} paper");
        assert_eq!(pa.hit, c.paper_hit, "case {n} paper hit");
    }
}

#[test]
fn evaluation_loop_over_scenes() {
    // The way an evaluation binary uses the module: one accumulator per variant, one call per
    // scene, means at the end.
    let mut paper = MetricsAccumulator::new(MetricOptions::paper());
    let mut upstream = MetricsAccumulator::new(MetricOptions::with_variant(MetricVariant::Upstream));
    for c in CASES {
        let gt = traj(c.gt);
        let preds: Vec<Vec<[f64; 2]>> = c.preds.iter().map(|p| traj(p)).collect();
        paper.add_scene(&preds, &gt).unwrap();
        upstream.add_scene(&preds, &gt).unwrap();
    }
    let (p, u) = (paper.summary().unwrap(), upstream.summary().unwrap());
    assert_eq!((p.scenes, u.scenes), (CASES.len(), CASES.len()));
    let n = CASES.len() as f64;
    let mean = |f: &dyn Fn(&NumpyCase) -> f64| CASES.iter().map(f).sum::<f64>() / n;
    assert_eq!(p.min_ade, mean(&|c| f64::from_bits(c.paper[0])));
    assert_eq!(u.min_fde, mean(&|c| f64::from_bits(c.upstream[1])));
    assert_eq!(u.hd, mean(&|c| f64::from_bits(c.upstream[2])));
    assert_eq!(p.hit_rate, CASES.iter().filter(|c| c.paper_hit).count() as f64 / n);
    assert_eq!(u.hit_rate, CASES.iter().filter(|c| c.upstream_hit).count() as f64 / n);
    // Lateral-only distances are never larger than point-wise ones here.
    assert!(u.min_ade <= p.min_ade);
}
