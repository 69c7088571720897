"""Small site configurations the tests build their own variants from."""

from __future__ import annotations

from evdispatch.paths import CONFIG_DIR


def site_dict(bess_port: int = 15021, pmu_port: int = 4712, bus_port: int = 17447,
              period_s: float = 30.0, **realtime) -> dict:
    """A two-bus site: the GCP with a PMU (voltage and current), one BESS (Modbus)."""
    return {
        "site": {"id": "t", "timezone": "Europe/Zurich", "latitude": 46.5, "longitude": 6.6},
        "grid": {
            "limits": {"gcp_s_max_kva": 400},
            "buses": [{"id": "B01", "kv": 20.0, "slack": True}, {"id": "B02", "kv": 0.4}],
            "transformers": [{"id": "T1", "hv": "B01", "lv": "B02", "s_kva": 400,
                              "vk_pct": 6.0, "vkr_pct": 1.1}],
        },
        "resources": {
            "loads": [{"id": "L1", "bus": "B02", "p_peak_kw": 20}],
            "bess": [{"id": "BESS1", "bus": "B02", "e_kwh": 100, "s_kva": 50,
                      "soc_min": 0.1, "soc_max": 0.9, "soc_init": 0.5}],
            "evcs": [{"id": "EVCS1", "bus": "B02", "max_active_plugs": 2, "p_max_kw": 30,
                      "plugs": [{"id": "P1", "p_max_kw": 22}, {"id": "P2", "p_max_kw": 22}]}],
        },
        "devices": [
            {"id": "BESS1", "driver": "bess_modbus", "host": "127.0.0.1", "port": bess_port,
             "registers": str(CONFIG_DIR / "registers" / "bess.yaml"), "poll_s": 0.2},
            {"id": "PMU-B01", "driver": "pmu_c37118", "host": "127.0.0.1", "port": pmu_port,
             "idcode": 1, "bus": "B01"},
        ],
        "bus": {"prefix": "t", "zenoh": {"mode": "peer",
                                         "listen": [f"tcp/127.0.0.1:{bus_port}"]}},
        "realtime": {"period_s": period_s, "stale_after_s": 5.0, **realtime},
        # no page: tests run at once, and the default port is the operator's (the web tests
        # set their own)
        "web": None,
    }
