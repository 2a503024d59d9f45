function out = hilSendFrame(RData)
%HILSENDFRAME  Send each Vantage acquisition to hil over TCP (wire version 2).
%
%   hilSendFrame(RData)      called by the Vantage sequence (Process classname 'External') with
%                            the receive buffer frame just transferred to the host.
%   hilSendFrame('start')    open the TCP server now (else the first acquisition does), so that
%                            hil can connect and read the hello before the laser fires.
%   ok = hilSendFrame('poll')  serve the link without an acquisition: notice a client that left,
%                            accept a waiting one and send it the hello; true while one is
%                            connected. MATLAB's tcpserver calls it on each new connection by
%                            itself (ConnectionChangedFcn); under Octave, or while no sequence
%                            runs, call it from a loop or a timer.
%   hilSendFrame('close')    release the TCP port and forget the configuration (use before
%                            changing hilCfg, or when the experiment ends).
%   hilSendFrame('selftest') check the byte layout and the CRC32 against known answers.
%
%   The bytes are defined in ../WIRE.md and in drivers/scanner/wire.py; this file must stay
%   consistent with both. In short: every connection opens with a hello (magic 'HILO', wire
%   version, sender version, samples, channels, fs, sound speed, pitch, t0, pulse-id offset, this
%   host's clock), then one frame message per acquisition: a 76-byte little-endian header (magic
%   'HILV', version 2, header length, frame counter, pulse id, trigger time in ns, n_samples,
%   n_channels, fs, sound speed, element pitch, t0, payload length), the int16 payload in
%   MATLAB's own column-major order (all samples of element 1, then element 2, ...), then the
%   CRC32 (zlib's) of header + payload as a little-endian uint32.
%
%   This host is the TCP server (tcpserver: MATLAB R2021a or later, or GNU Octave with the
%   instrument-control package); hil connects as the client, and may disconnect and reconnect at
%   any time. The frame counter advances on every call, whether or not a client is connected, so
%   hil sees what it missed as a counter gap.
%
% Configuration: an optional struct `hilCfg` in the base workspace, read on the first call.
% Every field has a default; the acquisition fields default to values derived from the SetUp
% script's own Trans, Receive and Resource structures (also read from the base workspace).
%   hilCfg.port             TCP port to listen on            (default 30100, as hil's rig file)
%   hilCfg.address          address to listen on                          (default '0.0.0.0')
%   hilCfg.writeTimeout_s   a client that stops reading longer than this is dropped (default 2)
%   hilCfg.receiveIndex     which Receive() entry's rows make up the frame (default 1)
%   hilCfg.rows             sample rows of RData to send       (Receive(k).startSample:endSample)
%   hilCfg.columns          RData column of each element, in element order (Trans.Connector)
%   hilCfg.fs_hz            sampling rate of RData                         (from Receive/Trans)
%   hilCfg.sound_speed_m_s  the speed of sound the sequence assumes (Resource.Parameters)
%   hilCfg.element_pitch_m  element pitch                                  (from Trans)
%   hilCfg.t0_s             time of the first sent sample after the laser trigger
%                           (default 2*startDepth/frequency + triggerDelay_s)
%   hilCfg.triggerDelay_s   delay from the laser's sync output to the acquisition start (0)
%   hilCfg.callLatency_s    typical delay from the trigger to this call; subtracted from the
%                           host time to estimate the trigger time (default 0; hil's temporal
%                           calibration measures what remains)
%   hilCfg.pulseIdOffset    added to the acquisition count to form pulse_id (default 0)
%
% Hooking it into a SetUp script (illustrative; compare with your release's examples that use
% an 'External' Process, in particular for the trigger-in condition names). The acquisition and
% the send are kept in step with the documented sequence controls: the processing event waits
% for its frame's transfer (waitForTransferComplete), releases the buffer when done
% (markTransferProcessed), and a 'sync' keeps the hardware sequencer from running ahead of this
% function, so that each laser trigger gives exactly one call. A trigger that arrives while the
% sequence is not waiting is lost to the Vantage but counted by hil's trigger box: hil pairs
% frames and pulses by time and reports it (docs/real_rig_scanner.md).
%
%   clear hilSendFrame                     % drop a previous run's server and configuration
%   hilCfg.port = 30100;                   % SetUp scripts run in the base workspace
%
%   Process(1).classname = 'External';
%   Process(1).method = 'hilSendFrame';
%   Process(1).Parameters = {'srcbuffer', 'receive', ... % hand over the RcvData buffer
%                            'srcbufnum', 1, ...
%                            'srcframenum', -1, ...      % the frame just transferred
%                            'dstbuffer', 'none'};
%   % (Vantage 4.x may also require the function to be listed in the EF / external function
%   %  definitions of the script; check your release.)
%
%   SeqControl(1).command = 'triggerIn';   % wait for the laser's Q-switch sync
%   SeqControl(1).condition = 'Trigger_1_Rising';
%   SeqControl(1).argument = 0;            % see your release: 0 waits without a timeout
%   SeqControl(2).command = 'jump';
%   SeqControl(2).argument = 1;
%   SeqControl(3).command = 'sync';        % hardware waits for the software before looping
%   nsc = 4;
%   n = 1;
%   for i = 1:Resource.RcvBuffer(1).numFrames
%       Event(n).info = 'laser trigger, receive only';
%       Event(n).tx = 1;                   % a TX entry with zero apodisation: no transmit
%       Event(n).rcv = i;                  % Receive(i).framenum = i, acqNum = 1
%       Event(n).recon = 0;
%       Event(n).process = 0;
%       SeqControl(nsc).command = 'transferToHost';
%       tth = nsc;
%       Event(n).seqControl = [1, tth];
%       nsc = nsc + 1;
%       n = n + 1;
%       Event(n).info = 'send the frame to hil, once it is on the host';
%       Event(n).tx = 0;
%       Event(n).rcv = 0;
%       Event(n).recon = 0;
%       Event(n).process = 1;              % Process(1): this function
%       SeqControl(nsc).command = 'waitForTransferComplete';
%       SeqControl(nsc).argument = tth;
%       SeqControl(nsc + 1).command = 'markTransferProcessed';
%       SeqControl(nsc + 1).argument = tth;
%       Event(n).seqControl = [nsc, nsc + 1];
%       nsc = nsc + 2;
%       n = n + 1;
%   end
%   Event(n - 1).seqControl = [Event(n - 1).seqControl, 3, 2];   % sync, then loop back
%
%   hilSendFrame('start');                 % before VSX: hil's doctor sees the hello at once
%
% Timing: one acquisition per laser trigger, so the acquisition count is the trigger count
% (pulse_id) and this function must return well within the 100 ms between pulses at 10 Hz: a
% 1024 x 64 frame takes a few milliseconds here, its CRC32 computed on whole vectors.
% write() blocks while hil's receive window is full; hil reads continuously into a queue, so
% that only happens when hil has stalled, and writeTimeout_s bounds it.

persistent st

if ischar(RData) || isstring(RData)
    switch char(RData)
        case 'start'
            if isempty(st)
                st = localStart();
            end
        case 'poll'
            if isempty(st)
                st = localStart();
            end
            st = localService(st, localNowNs());
            if nargout > 0
                out = ~isempty(st.client);
            end
        case 'close'
            st = [];              % deleting the tcpserver object releases the port
        case 'selftest'
            localSelfTest();
        otherwise
            error('hilSendFrame:command', 'unknown command "%s"', char(RData));
    end
    return
end

% The host clock is read first, as close to the trigger as this function gets.
tNs = localNowNs();

if isempty(st)
    st = localStart();
end
st = localService(st, tNs);

counter = st.frameCounter;
st.frameCounter = st.frameCounter + 1;   % every acquisition, sent or not
if isempty(st.client)
    return
end

pulseId = counter + uint64(st.cfg.pulseIdOffset);
tNs = tNs - int64(round(st.cfg.callLatency_s * 1e9));
msg = localEncode(RData(st.cfg.rows, st.cfg.columns), counter, pulseId, tNs, st.cfg);
try
    write(st.server, msg, 'uint8');
catch err
    % The client went away or stopped reading: drop this frame; the counter gap tells hil.
    fprintf('hilSendFrame: write of frame %d failed: %s\n', counter, err.message);
    st.client = '';
end
end


function st = localStart()
localCheckEndian();
if exist('OCTAVE_VERSION', 'builtin') && ~exist('tcpserver')  %#ok<EXIST>
    pkg('load', 'instrument-control');
end
st = struct();
st.cfg = localConfig();
st.server = tcpserver(st.cfg.address, st.cfg.port, 'Timeout', st.cfg.writeTimeout_s);
st.frameCounter = uint64(0);
st.client = '';          % 'address:port' of the client that has had its hello
try
    % MATLAB: greet a client the moment it connects, even while no acquisition runs. Octave's
    % tcpserver has no such callback (the assignment fails); 'poll' and each frame do it there.
    st.server.ConnectionChangedFcn = @(~, ~) hilSendFrame('poll');
catch
end
fprintf('hilSendFrame: listening on %s:%d\n', st.cfg.address, st.cfg.port);
end


function st = localService(st, tNs)
% Notice a client that left, accept a waiting one, and send a new client its hello.
try
    % Reading the input is how Octave's tcpserver learns that the client closed (hil never
    % writes, so anything readable is the end of the stream); MATLAB tracks it by itself.
    flush(st.server, 'input');
catch
end
if ~st.server.Connected
    if ~isempty(st.client)
        fprintf('hilSendFrame: hil disconnected at frame %d\n', st.frameCounter);
        st.client = '';
    end
    return
end
client = sprintf('%s:%d', char(st.server.ClientAddress), double(st.server.ClientPort));
if strcmp(client, st.client)
    return
end
try
    write(st.server, localHello(st.cfg, tNs), 'uint8');
    st.client = client;
    fprintf('hilSendFrame: hello sent to %s\n', client);
catch err
    fprintf('hilSendFrame: hello to %s failed: %s\n', client, err.message);
    st.client = '';
end
end


function v = localSenderVersion()
v = 'hilSendFrame 2.0';
end


function msg = localHello(cfg, tNs)
% The hello message of wire version 2 (96 bytes and the CRC32).
name = zeros(1, 32, 'uint8');
v = uint8(localSenderVersion());
name(1:numel(v)) = v;
body = [uint8('HILO'), ...
    typecast(uint16(2), 'uint8'), ...                        % wire version
    typecast(uint16(96), 'uint8'), ...                       % hello length before the CRC
    name, ...
    typecast(uint32(numel(cfg.rows)), 'uint8'), ...
    typecast(uint32(numel(cfg.columns)), 'uint8'), ...
    typecast(double(cfg.fs_hz), 'uint8'), ...
    typecast(double(cfg.sound_speed_m_s), 'uint8'), ...
    typecast(double(cfg.element_pitch_m), 'uint8'), ...
    typecast(double(cfg.t0_s), 'uint8'), ...
    typecast(int64(cfg.pulseIdOffset), 'uint8'), ...
    typecast(int64(tNs), 'uint8')];
if numel(body) ~= 96
    error('hilSendFrame:hello', 'hello is %d bytes, expected 96', numel(body));
end
msg = [body, typecast(localCrc32(body), 'uint8')];
end


function msg = localEncode(block, counter, pulseId, tNs, cfg)
% One frame message; also used by the self test.
if ~isa(block, 'int16')
    block = int16(block);
end
[nSamples, nChannels] = size(block);
payload = typecast(reshape(block, 1, []), 'uint8');  % column-major, little-endian (x86)
header = [uint8('HILV'), ...
    typecast(uint16(2), 'uint8'), ...                        % wire version
    typecast(uint16(76), 'uint8'), ...                       % header length
    typecast(uint64(counter), 'uint8'), ...
    typecast(uint64(pulseId), 'uint8'), ...
    typecast(int64(tNs), 'uint8'), ...
    typecast(uint32(nSamples), 'uint8'), ...
    typecast(uint32(nChannels), 'uint8'), ...
    typecast(double(cfg.fs_hz), 'uint8'), ...
    typecast(double(cfg.sound_speed_m_s), 'uint8'), ...
    typecast(double(cfg.element_pitch_m), 'uint8'), ...
    typecast(double(cfg.t0_s), 'uint8'), ...
    typecast(uint32(numel(payload)), 'uint8')];
if numel(header) ~= 76
    error('hilSendFrame:header', 'header is %d bytes, expected 76', numel(header));
end
body = [header, payload];
msg = [body, typecast(localCrc32(body), 'uint8')];
end


function crc = localCrc32(bytes)
% CRC-32 as zlib computes it (reflected polynomial 0xEDB88320, init and final xor 0xFFFFFFFF),
% on whole vectors, so that it is fast in plain MATLAB and in Octave, without Java.
%
% The CRC register is linear over GF(2): the register after a block B that follows a block A is
% Z_|B|(reg(A)) xor reg(B), where Z_n, "feed n zero bytes", is a linear map of the 32-bit state.
% So the message is cut into lanes of 128 bytes, all lanes run the table-driven byte loop side by
% side (128 vector steps), and neighbouring lanes are then combined pairwise, log2(lanes) rounds
% of vector operations; Z_n is applied as four 256-entry tables (one per byte of the state) and
% squared from one round to the next. zlib's initial value is the same as inverting the first
% four bytes and starting from zero, and leading zero bytes leave a zero register as it is, so
% the message is padded at the front.
persistent table zeroLane
laneBytes = 128;
if isempty(table)
    table = zeros(256, 1, 'uint32');
    for n = 0:255
        c = uint32(n);
        for k = 1:8
            if bitand(c, uint32(1))
                c = bitxor(uint32(3988292384), bitshift(c, -1));  % 0xEDB88320
            else
                c = bitshift(c, -1);
            end
        end
        table(n + 1) = c;
    end
    % Z_1 on the 32 basis states (one zero byte fed to the register holding bit i alone), then
    % squared up to Z_laneBytes.
    e = bitshift(uint32(1), (0:31)');
    zeroLane = bitxor(table(bitand(e, uint32(255)) + 1), bitshift(e, -8));
    for k = 1:log2(laneBytes)
        zeroLane = localApply(localByteTables(zeroLane), zeroLane);
    end
end
data = uint32(bytes(:));
if numel(data) < 4
    data = [data; zeros(4 - numel(data), 1, 'uint32')];   % not reached: every message is longer
end
data(1:4) = bitxor(data(1:4), uint32(255));
nLanes = ceil(numel(data) / laneBytes);
lanes = reshape([zeros(nLanes * laneBytes - numel(data), 1, 'uint32'); data], laneBytes, nLanes).';
reg = zeros(nLanes, 1, 'uint32');
for col = 1:laneBytes
    reg = bitxor(table(bitand(bitxor(reg, lanes(:, col)), uint32(255)) + 1), bitshift(reg, -8));
end
basis = zeroLane;                                   % Z_len on the basis, len = the block length
while numel(reg) > 1
    if mod(numel(reg), 2)
        reg = [uint32(0); reg];                     % a zero block in front changes nothing
    end
    tabs = localByteTables(basis);
    reg = bitxor(localApply(tabs, reg(1:2:end)), reg(2:2:end));
    basis = localApply(tabs, basis);                % Z_2len = Z_len after Z_len
end
crc = bitxor(reg, uint32(4294967295));
end


function tabs = localByteTables(basis)
% 256 x 4 tables of the linear map whose images of the 32 basis states are `basis`: entry v of
% table b is the xor of the images of the bits set in v, i.e. a product over GF(2).
persistent byteBits weights
if isempty(byteBits)
    byteBits = mod(floor((0:255)' ./ 2 .^ (0:7)), 2);     % 256 x 8
    weights = 2 .^ (0:31)';
end
basisBits = mod(floor(double(basis) ./ 2 .^ (0:31)), 2);  % 32 x 32, row i = image of bit i
tabs = zeros(256, 4, 'uint32');
for b = 0:3
    tabs(:, b + 1) = uint32(mod(byteBits * basisBits(8 * b + (1:8), :), 2) * weights);
end
end


function v = localApply(tabs, v)
v = bitxor(bitxor(tabs(bitand(v, uint32(255)) + 1, 1), tabs(bitand(bitshift(v, -8), uint32(255)) + 1, 2)), ...
           bitxor(tabs(bitand(bitshift(v, -16), uint32(255)) + 1, 3), tabs(bitshift(v, -24) + 1, 4)));
end


function tNs = localNowNs()
% UNIX time in ns on this host; resolution about a microsecond. Octave's time() is UNIX time;
% MATLAB has no such builtin and goes through datetime.
if exist('OCTAVE_VERSION', 'builtin')
    s = time();
else
    s = posixtime(datetime('now', 'TimeZone', 'UTC'));
end
whole = floor(s);
tNs = int64(whole) * int64(1000000000) + int64(round((s - whole) * 1e6)) * int64(1000);
end


function localCheckEndian()
[~, ~, endian] = computer();
if endian ~= 'L'
    error('hilSendFrame:endian', 'the wire format is little-endian; this host is not');
end
end


function cfg = localConfig()
cfg = struct();
if evalin('base', 'exist(''hilCfg'', ''var'')')
    cfg = evalin('base', 'hilCfg');
end
cfg = localDefault(cfg, 'port', 30100);
cfg = localDefault(cfg, 'address', '0.0.0.0');
cfg = localDefault(cfg, 'writeTimeout_s', 2);
cfg = localDefault(cfg, 'receiveIndex', 1);
cfg = localDefault(cfg, 'triggerDelay_s', 0);
cfg = localDefault(cfg, 'callLatency_s', 0);
cfg = localDefault(cfg, 'pulseIdOffset', 0);

needed = {'rows', 'columns', 'fs_hz', 'sound_speed_m_s', 'element_pitch_m', 't0_s'};
if all(isfield(cfg, needed))
    return
end
Trans = evalin('base', 'Trans');
Receive = evalin('base', 'Receive');
Resource = evalin('base', 'Resource');
r = Receive(cfg.receiveIndex);
f_hz = Trans.frequency * 1e6;                      % Trans.frequency is in MHz
c_m_s = Resource.Parameters.speedOfSound;
if ~isfield(cfg, 'rows')
    cfg.rows = r.startSample:r.endSample;
end
if ~isfield(cfg, 'columns')
    cfg.columns = reshape(Trans.Connector, 1, []);
end
if ~isfield(cfg, 'fs_hz')
    if isfield(r, 'decimSampleRate') && ~isempty(r.decimSampleRate)
        cfg.fs_hz = r.decimSampleRate * 1e6;        % MHz
    else
        cfg.fs_hz = r.samplesPerWave * f_hz;
    end
end
if ~isfield(cfg, 'sound_speed_m_s')
    cfg.sound_speed_m_s = c_m_s;
end
if ~isfield(cfg, 'element_pitch_m')
    if isfield(Trans, 'spacingMm') && ~isempty(Trans.spacingMm)
        cfg.element_pitch_m = Trans.spacingMm * 1e-3;
    else
        cfg.element_pitch_m = Trans.spacing * c_m_s / f_hz;   % spacing in wavelengths
    end
end
if ~isfield(cfg, 't0_s')
    % startDepth is in wavelengths of a round trip; a receive-only photoacoustic acquisition
    % starts at the trigger, so the first sample lies 2*startDepth/f after it.
    cfg.t0_s = 2 * r.startDepth / f_hz + cfg.triggerDelay_s;
end
end


function s = localDefault(s, name, value)
if ~isfield(s, name) || isempty(s.(name))
    s.(name) = value;
end
end


function localSelfTest()
% Known answers shared with the Python side (tests/test_scanner.py checks the same numbers):
% zlib.crc32(b'123456789') == 0xCBF43926, the frame of samples(i, j) = i*1000 + j (0-based),
% whose payload starts with element 0's samples, and the hello of the same acquisition.
check = localCrc32(uint8('123456789'));
assert(check == uint32(3421780262), 'CRC32 check value wrong: %u', check);
[i, j] = ndgrid(0:2, 0:1);
block = int16(i * 1000 + j);
cfg = struct('fs_hz', 20.8e6, 'sound_speed_m_s', 1540, 'element_pitch_m', 0.3e-3, 't0_s', 1.5e-6, ...
             'rows', 1:3, 'columns', 1:2, 'pulseIdOffset', 4);
msg = localEncode(block, uint64(7), uint64(9), int64(-5), cfg);
assert(numel(msg) == 76 + 3 * 2 * 2 + 4, 'message length wrong');
assert(isequal(msg(1:4), uint8('HILV')), 'magic wrong');
assert(isequal(typecast(msg(77:82), 'int16'), int16([0 1000 2000])), 'payload is not column-major');
assert(typecast(msg(9:16), 'uint64') == 7 && typecast(msg(25:32), 'int64') == -5, 'counters wrong');
assert(typecast(msg(end-3:end), 'uint32') == uint32(1808183674), 'frame differs from wire.py');
hello = localHello(cfg, int64(-5));
name = zeros(1, 32, 'uint8');
name(1:8) = uint8('selftest');
hello(9:40) = name;                                  % the Python known answer's sender name
hello(end-3:end) = typecast(localCrc32(hello(1:end-4)), 'uint8');
assert(numel(hello) == 100 && isequal(hello(1:4), uint8('HILO')), 'hello layout wrong');
assert(typecast(hello(end-3:end), 'uint32') == uint32(2201775503), 'hello differs from wire.py');
fprintf('hilSendFrame: self test passed\n');
end
