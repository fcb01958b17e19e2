"""laser-data digest: per-episode content digests find the first episode where two files part."""

import json

import numpy as np

from laser_train.data import cli
from laser_train.data import digest as dg
from laser_train.data.generate import write_npz


def _dataset(episodes=4, steps=5, seed=0):
    rng = np.random.default_rng(seed)
    n = episodes * steps
    terminals = np.zeros(n, bool)
    terminals[steps - 1 :: steps] = True
    return {
        'observations': rng.standard_normal((n, 3)).astype(np.float32),
        'actions': rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        'terminals': terminals,
    }


def test_episode_bounds_follow_terminals():
    t = np.array([0, 0, 1, 0, 1, 0, 0], bool)
    assert dg.episode_bounds(t) == [(0, 3), (3, 5), (5, 7)]  # the last one unfinished
    assert dg.episode_bounds(np.array([0, 1], bool)) == [(0, 2)]


def test_one_ulp_in_one_episode_changes_only_that_digest():
    a = _dataset()
    b = {k: v.copy() for k, v in a.items()}
    b['actions'][12, 1] = np.nextafter(b['actions'][12, 1], np.float32(2))  # row 12: episode 2
    da, db = dg.episode_digests(a), dg.episode_digests(b)
    assert len(da) == 4 and len(set(da)) == 4
    assert [i for i in range(4) if da[i] != db[i]] == [2]
    cmp = dg.compare({'episodes': da}, {'episodes': db})
    assert (
        cmp['first_differing_episode'] == 2
        and cmp['differing_episodes'] == 1
        and not cmp['same_content']
    )
    # a dtype change with the same bytes' meaning is a content change too
    c = dict(a, terminals=a['terminals'].astype(np.uint8))
    assert dg.episode_digests(c) != da


def test_digests_ignore_compression_and_count_missing_episodes(tmp_path):
    data = _dataset()
    write_npz(str(tmp_path / 'z.npz'), data)
    np.savez(tmp_path / 'plain.npz', **data)  # uncompressed: other bytes, same content
    z, plain = (
        dg.file_digests(str(tmp_path / 'z.npz')),
        dg.file_digests(str(tmp_path / 'plain.npz')),
    )
    assert z['sha256'] != plain['sha256'] and z['episodes'] == plain['episodes']
    assert dg.compare(z, plain)['same_content']
    shorter = dict(plain, episodes=plain['episodes'][:3])
    cmp = dg.compare(z, shorter)
    assert cmp['first_differing_episode'] == 3 and cmp['differing_episodes'] == 1


def test_cli_digest_out_against_and_generate_metadata(tmp_path, capsys):
    data = _dataset()
    path = tmp_path / 'd-v0.npz'
    write_npz(str(path), data)
    ref = tmp_path / 'ref.json'
    assert cli.main(['digest', str(path), '--out', str(ref)]) == 0
    capsys.readouterr()
    assert cli.main(['digest', str(path), '--out', str(ref)]) == 2  # never overwritten
    assert 'already exists' in capsys.readouterr().err
    assert cli.main(['digest', str(path), '--against', str(ref)]) == 0
    assert json.loads(capsys.readouterr().out)['against']['same_content']

    data['observations'][7, 0] += 1e-6  # episode 1
    write_npz(str(path), data)
    assert cli.main(['digest', str(path), '--against', str(ref)]) == 1  # like cmp: differs
    out = json.loads(capsys.readouterr().out)['against']
    assert out['first_differing_episode'] == 1 and out['differing_episodes'] == 1

    # laser-data generate's .json holds the digests of both files, picked by name
    meta = tmp_path / 'meta.json'
    meta.write_text(
        json.dumps(
            {
                'sha256': {'d-v0.npz': 'x'},
                'episode_digests': {'d-v0.npz': json.loads(ref.read_text())['episodes']},
            }
        )
    )
    assert cli.main(['digest', str(path), '--against', str(meta)]) == 1
    assert json.loads(capsys.readouterr().out)['against']['first_differing_episode'] == 1
    other = tmp_path / 'e-v0.npz'
    write_npz(str(other), data)
    assert cli.main(['digest', str(other), '--against', str(meta)]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'not of e-v0.npz' in err

    (tmp_path / 'junk.npz').write_bytes(b'not a zip')
    assert cli.main(['digest', str(tmp_path / 'junk.npz')]) == 2
    assert 'cannot be read' in capsys.readouterr().err
