// nms pages: a JSON WebSocket channel to the display node, with clock sync.
//
// NmsChannel connects to ws://<host>/ws/<name>, reconnects after a loss, and pings the
// server every second: {"type": "ping", "t_page": s} -> {"type": "pong", "t_page", "t_server"}.
// Of the last 10 round trips it keeps the one with the smallest round-trip time (the least
// queueing) and takes the page-minus-server clock offset from it, assuming the server
// stamped the pong half-way through the round trip. Times are Unix seconds.
'use strict';

(function (global) {
  const PING_MS = 1000;
  const KEEP = 10;

  // the page's Unix time in seconds (the rAF timestamps share this time base)
  function pageNow() {
    return (performance.timeOrigin + performance.now()) / 1000;
  }

  class NmsChannel {
    constructor(name, onMessage, onState) {
      this.name = name;
      this.onMessage = onMessage;
      this.onState = onState || function () {};
      this.ws = null;
      this.connected = false;
      this.offset = 0;       // page minus server (s); 0 until the first pong
      this.rtt = null;       // round trip of the kept estimate (s)
      this.synced = false;
      this.trips = [];       // [rtt, offset] of the last KEEP pings
      this._timer = null;
      this._burst = 0;
      this.connect();
    }

    url() {
      const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
      return proto + '//' + location.host + '/ws/' + this.name;
    }

    connect() {
      const ws = new WebSocket(this.url());
      this.ws = ws;
      ws.onopen = () => {
        this.connected = true;
        this.onState(true);
        this._burst = 5;  // a quick first estimate, then one ping a second
        this.ping();
      };
      ws.onmessage = (ev) => {
        let msg;
        try {
          msg = JSON.parse(ev.data);
        } catch (e) {
          return;
        }
        if (msg.type === 'pong') {
          this._pong(msg);
        } else {
          this.onMessage(msg);
        }
      };
      ws.onclose = () => {
        const was = this.connected;
        this.connected = false;
        clearTimeout(this._timer);
        if (was) this.onState(false);
        setTimeout(() => this.connect(), 1000);
      };
      ws.onerror = () => {};  // onclose follows
    }

    send(msg) {
      if (this.connected && this.ws.readyState === WebSocket.OPEN) {
        this.ws.send(JSON.stringify(msg));
        return true;
      }
      return false;
    }

    ping() {
      clearTimeout(this._timer);
      this.send({type: 'ping', t_page: pageNow()});
      const wait = this._burst > 0 ? 100 : PING_MS;
      this._burst -= 1;
      this._timer = setTimeout(() => this.ping(), wait);
    }

    _pong(msg) {
      const t1 = pageNow();
      const t0 = msg.t_page;
      if (typeof t0 !== 'number' || typeof msg.t_server !== 'number') return;
      const rtt = t1 - t0;
      this.trips.push([rtt, (t0 + t1) / 2 - msg.t_server]);
      if (this.trips.length > KEEP) this.trips.shift();
      let best = this.trips[0];
      for (const trip of this.trips) {
        if (trip[0] < best[0]) best = trip;
      }
      this.rtt = best[0];
      this.offset = best[1];
      this.synced = true;
    }

    // a page time (Unix s) on the server's clock
    toServer(tPage) {
      return tPage - this.offset;
    }
  }

  global.NmsChannel = NmsChannel;
  global.nmsPageNow = pageNow;
})(window);
